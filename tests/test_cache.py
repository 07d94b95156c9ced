import json
import os

import pytest

from pipeline.core.cache import Cache, WorkdirLock, canonical_json, stage_key
from pipeline.core.errors import LockedError


def test_key_is_deterministic_and_sensitive():
    k = stage_key("sfm", "1", {"a": 1, "b": [1, 2]}, {"ingest": "abc"})
    assert k == stage_key("sfm", "1", {"b": [1, 2], "a": 1}, {"ingest": "abc"})
    assert k != stage_key("sfm", "2", {"a": 1, "b": [1, 2]}, {"ingest": "abc"})
    assert k != stage_key("sfm", "1", {"a": 2, "b": [1, 2]}, {"ingest": "abc"})
    assert k != stage_key("sfm", "1", {"a": 1, "b": [1, 2]}, {"ingest": "abd"})
    assert k != stage_key("sfm", "1", {"a": 1, "b": [1, 2]}, {"ingest": "abc"}, fingerprint=[["x.png", "00"]])
    assert canonical_json({"b": 1, "a": 2}) == '{"a":2,"b":1}'


def _publish(cache, stage="s", key="k1", content=b"hello"):
    tmp = cache.begin(stage)
    (tmp / "sub").mkdir()
    (tmp / "sub" / "f.bin").write_bytes(content)
    return cache.publish(stage, key, tmp, {"params": {}})


def test_publish_then_lookup(tmp_path):
    cache = Cache(tmp_path)
    art = _publish(cache)
    assert (art.path / "artifact.json").is_file()
    meta = json.loads((art.path / "artifact.json").read_text())
    assert meta["files"][0]["path"] == "sub/f.bin" and meta["files"][0]["size"] == 5
    found, _ = cache.lookup("s", "k1")
    assert found is not None and found.file("sub/f.bin").read_bytes() == b"hello"
    assert not list((tmp_path / "cache" / "s").glob(".tmp-*"))


def test_unpublished_folder_is_never_trusted(tmp_path):
    cache = Cache(tmp_path)
    tmp = cache.begin("s")
    (tmp / "f").write_text("partial")
    # a killed run leaves this behind; nothing is published under any key
    assert cache.lookup("s", "k1")[0] is None
    # a folder at the key without artifact.json (e.g. copied by hand) is not trusted either
    (tmp_path / "cache" / "s" / "k1").mkdir()
    (tmp_path / "cache" / "s" / "k1" / "f").write_text("x")
    assert cache.verify("s", "k1") == ("missing", "not computed")
    cache.begin("s")  # the next run cleans stale temporaries
    assert not tmp.exists()


def test_changed_file_is_detected(tmp_path):
    cache = Cache(tmp_path)
    art = _publish(cache)
    f = art.file("sub/f.bin")
    f.write_bytes(b"HELLO")  # same size, new content and mtime
    assert cache.verify("s", "k1")[0] == "corrupt"
    # even with the original mtime restored, a deep check sees it
    rec = json.loads((art.path / "artifact.json").read_text())["files"][0]
    os.utime(f, ns=(rec["mtime_ns"], rec["mtime_ns"]))
    assert cache.verify("s", "k1")[0] == "ok"
    assert cache.verify("s", "k1", deep=True)[0] == "corrupt"
    f.unlink()
    assert cache.verify("s", "k1") == ("corrupt", "file sub/f.bin is missing")


def test_republish_replaces_corrupt_artifact(tmp_path):
    cache = Cache(tmp_path)
    art = _publish(cache)
    art.file("sub/f.bin").write_bytes(b"bad!!")
    _publish(cache, content=b"fresh")
    found, _ = cache.lookup("s", "k1", deep=True)
    assert found.file("sub/f.bin").read_bytes() == b"fresh"


def test_lock_refuses_second_holder(tmp_path):
    with WorkdirLock(tmp_path):
        with pytest.raises(LockedError, match="in use by another ibr run"):
            with WorkdirLock(tmp_path):
                pass
        with pytest.raises(LockedError, match="after waiting"):
            with WorkdirLock(tmp_path, wait_s=0.3):
                pass
    with WorkdirLock(tmp_path):  # released
        pass


def test_remove(tmp_path):
    cache = Cache(tmp_path)
    _publish(cache, "a", "k")
    _publish(cache, "b", "k")
    assert cache.remove("a") == 1
    assert cache.lookup("a", "k")[0] is None and cache.lookup("b", "k")[0] is not None
    assert cache.remove() == 1
