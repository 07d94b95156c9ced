"""The on-disk artifact cache: content-addressed stage outputs under a workdir.

Layout::

    <workdir>/cache/<stage>/<key>/           one published artifact
        ...files written by the stage...
        artifact.json                        written last; its presence marks the artifact complete
    <workdir>/cache/<stage>/.tmp-<random>/   a stage run in progress (never trusted)
    <workdir>/cache/<stage>/.resume-<key>/   checkpoints of an unfinished run of that key
    <workdir>/.lock                          held by the process that writes this workdir

A stage writes into a temporary folder; `publish` records every file's size and sha256
in `artifact.json`, then renames the folder into place. A killed run leaves only a
`.tmp-*` folder, which the next run under the lock deletes.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import secrets
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from .errors import LockedError

ARTIFACT_JSON = "artifact.json"


def canonical_json(obj) -> str:
    """Deterministic JSON: sorted keys, no whitespace, NaN refused."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def stage_key(name: str, version: str, params: dict, input_keys: dict[str, str], fingerprint=None) -> str:
    """sha256 over the stage name, version, canonical parameters, input keys and, for
    source stages, a fingerprint of the source content (e.g. the photos' hashes)."""
    payload = {"stage": name, "version": version, "params": params, "inputs": input_keys}
    if fingerprint is not None:
        payload["source"] = fingerprint
    return sha256_bytes(canonical_json(payload).encode())


@dataclass(frozen=True)
class Artifact:
    """A published stage output: its folder and its parsed artifact.json."""

    stage: str
    key: str
    path: Path
    meta: dict

    def file(self, rel: str) -> Path:
        return self.path / rel

    @property
    def data(self) -> dict:
        """Stage-defined metadata recorded at publish time."""
        return self.meta.get("data", {})


def _list_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.name != ARTIFACT_JSON)


class Cache:
    """Artifacts of one workdir."""

    def __init__(self, workdir: Path):
        self.workdir = Path(workdir)
        self.root = self.workdir / "cache"

    def path(self, stage: str, key: str) -> Path:
        return self.root / stage / key

    # -- reading -----------------------------------------------------------------

    def verify(self, stage: str, key: str, deep: bool = False) -> tuple[str, str]:
        """('ok' | 'missing' | 'corrupt', detail).

        Quick check: every recorded file exists with its size and modification time; a
        file whose mtime changed is re-hashed. `deep` re-hashes every file.
        """
        folder = self.path(stage, key)
        meta_path = folder / ARTIFACT_JSON
        if not meta_path.is_file():
            return "missing", "not computed"
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            return "corrupt", f"unreadable {ARTIFACT_JSON}: {e}"
        if meta.get("key") != key or meta.get("stage") != stage:
            return "corrupt", f"{ARTIFACT_JSON} names another artifact"
        for rec in meta.get("files", []):
            p = folder / rec["path"]
            try:
                st = p.stat()
            except FileNotFoundError:
                return "corrupt", f"file {rec['path']} is missing"
            if st.st_size != rec["size"]:
                return "corrupt", f"file {rec['path']} changed size"
            if deep or st.st_mtime_ns != rec["mtime_ns"]:
                if sha256_file(p) != rec["sha256"]:
                    return "corrupt", f"file {rec['path']} changed content"
        return "ok", ""

    def load(self, stage: str, key: str) -> Artifact:
        folder = self.path(stage, key)
        return Artifact(stage, key, folder, json.loads((folder / ARTIFACT_JSON).read_text()))

    def lookup(self, stage: str, key: str, deep: bool = False) -> tuple[Artifact | None, str]:
        """The artifact if it is published and intact, else (None, reason)."""
        status, detail = self.verify(stage, key, deep)
        if status == "ok":
            return self.load(stage, key), ""
        return None, detail

    def entries(self) -> list[Artifact]:
        """Every published artifact (valid or not), for status and clean."""
        out = []
        if not self.root.is_dir():
            return out
        for stage_dir in sorted(self.root.iterdir()):
            if not stage_dir.is_dir():
                continue
            for d in sorted(stage_dir.iterdir()):
                if d.name.startswith(".") or not (d / ARTIFACT_JSON).is_file():
                    continue
                try:
                    meta = json.loads((d / ARTIFACT_JSON).read_text())
                except (OSError, json.JSONDecodeError):
                    meta = {}
                out.append(Artifact(stage_dir.name, d.name, d, meta))
        return out

    # -- writing (hold the workdir lock) ---------------------------------------------

    def begin(self, stage: str) -> Path:
        """A fresh temporary folder for a run of `stage`; stale ones are removed first."""
        stage_dir = self.root / stage
        stage_dir.mkdir(parents=True, exist_ok=True)
        for old in stage_dir.glob(".tmp-*"):
            shutil.rmtree(old, ignore_errors=True)
        tmp = stage_dir / f".tmp-{secrets.token_hex(6)}"
        tmp.mkdir()
        return tmp

    def sweep(self) -> list[Path]:
        """Remove every unpublished temporary folder (`.tmp-*`) a killed run left behind;
        hold the lock. Checkpoints (`.resume-*`) stay: a later run of their key resumes."""
        removed = []
        if self.root.is_dir():
            for stage_dir in self.root.iterdir():
                if stage_dir.is_dir():
                    for old in stage_dir.glob(".tmp-*"):
                        shutil.rmtree(old, ignore_errors=True)
                        removed.append(old)
        return removed

    def resume_dir(self, stage: str, key: str) -> Path:
        """A folder that outlives an interrupted run of (stage, key), for its checkpoints."""
        d = self.root / stage / f".resume-{key}"
        d.mkdir(parents=True, exist_ok=True)
        return d

    def publish(self, stage: str, key: str, tmp: Path, meta: dict) -> Artifact:
        """Record the files of `tmp`, write artifact.json last, and rename into place."""
        files = []
        for p in _list_files(tmp):
            st = p.stat()
            files.append(
                {"path": p.relative_to(tmp).as_posix(), "size": st.st_size, "sha256": sha256_file(p), "mtime_ns": st.st_mtime_ns}
            )
        meta = dict(meta, stage=stage, key=key, files=files, created=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
        meta_tmp = tmp / (ARTIFACT_JSON + ".part")
        meta_tmp.write_text(json.dumps(meta, indent=1, allow_nan=False))
        _fsync_file(meta_tmp)
        os.replace(meta_tmp, tmp / ARTIFACT_JSON)
        final = self.path(stage, key)
        if final.exists():  # a corrupt copy being replaced
            trash = final.parent / f".tmp-old-{secrets.token_hex(6)}"
            os.replace(final, trash)
            shutil.rmtree(trash, ignore_errors=True)
        os.replace(tmp, final)
        return Artifact(stage, key, final, meta)

    def discard(self, tmp: Path) -> None:
        shutil.rmtree(tmp, ignore_errors=True)

    def remove(self, stage: str | None = None) -> int:
        """Delete the artifacts of one stage (or all); returns how many were removed."""
        if not self.root.is_dir():
            return 0
        stage_dirs = [self.root / stage] if stage else [d for d in self.root.iterdir() if d.is_dir()]
        n = 0
        for stage_dir in stage_dirs:
            if not stage_dir.is_dir():
                continue
            n += sum(1 for d in stage_dir.iterdir() if d.is_dir() and not d.name.startswith("."))
            shutil.rmtree(stage_dir, ignore_errors=True)
        return n


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def folder_size(path: Path) -> int:
    return sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())


class WorkdirLock:
    """An exclusive flock on `<workdir>/.lock` for the duration of a run.

    `wait_s` = 0 refuses at once when another process holds it; > 0 waits that long.
    """

    def __init__(self, workdir: Path, wait_s: float = 0.0):
        self.path = Path(workdir) / ".lock"
        self.wait_s = wait_s
        self._fd: int | None = None

    def __enter__(self) -> "WorkdirLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = time.monotonic() + self.wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = _read_holder(fd)
                    os.close(fd)
                    waited = f" after waiting {self.wait_s:g} s" if self.wait_s else ""
                    raise LockedError(
                        f"workdir {self.path.parent} is in use by another ibr run ({holder}){waited}; "
                        "wait for it to finish or pass --wait-lock SECONDS"
                    ) from None
                time.sleep(0.2)
        os.ftruncate(fd, 0)
        os.write(fd, f"pid {os.getpid()} since {time.strftime('%H:%M:%S')}\n".encode())
        self._fd = fd
        return self

    def __exit__(self, *exc) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def _read_holder(fd: int) -> str:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        return os.read(fd, 200).decode(errors="replace").strip() or "unknown process"
    except OSError:
        return "unknown process"
