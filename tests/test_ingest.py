"""ingest: formats, orientation, bad files, and the failure paths of the spine issue."""

import json

import cv2
import numpy as np
from click.testing import CliRunner
from PIL import Image

from pipeline.cli import cli
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline
from pipeline.stages.ingest import decode_rgb8


def _photo(seed: int, w=64, h=48) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def _folder(path, n=3, start=0):
    path.mkdir(parents=True, exist_ok=True)
    for i in range(start, start + n):
        Image.fromarray(_photo(i)).save(path / f"img_{i:02d}.jpg", quality=95)
    return path


def _ingest(photos, workdir):
    records, arts = run_pipeline(photos, workdir, build_config(None, (), {}), until="ingest", show_progress=False)
    return json.loads(arts["ingest"].file("manifest.json").read_text()), arts["ingest"]


def test_decode_16bit_png(tmp_path):
    rgb16 = (np.random.default_rng(0).random((10, 12, 3)) * 65535).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(rgb16, cv2.COLOR_RGB2BGR))
    out = decode_rgb8(tmp_path / "a.png")
    assert out.dtype == np.uint8 and out.shape == (10, 12, 3)
    assert np.abs(out.astype(int) - np.round(rgb16 / 257.0)).max() <= 1
    g16 = (np.random.default_rng(1).random((10, 12)) * 65535).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "g.png"), g16)
    g = decode_rgb8(tmp_path / "g.png")
    assert g.shape == (10, 12, 3) and np.abs(g[..., 0].astype(int) - np.round(g16 / 257.0)).max() <= 1


def test_decode_gray_rgba_palette(tmp_path):
    Image.fromarray(_photo(0)[..., 0]).save(tmp_path / "gray.png")
    Image.fromarray(np.dstack([_photo(1), np.full((48, 64), 128, np.uint8)])).save(tmp_path / "rgba.png")
    Image.fromarray(_photo(2)).convert("P").save(tmp_path / "pal.png")
    for name in ("gray.png", "rgba.png", "pal.png"):
        out = decode_rgb8(tmp_path / name)
        assert out.shape == (48, 64, 3) and out.dtype == np.uint8


def test_exif_orientation_is_applied(tmp_path):
    im = Image.fromarray(_photo(0, w=60, h=40))
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise on display
    im.save(tmp_path / "rot.jpg", exif=exif, quality=95)
    out = decode_rgb8(tmp_path / "rot.jpg")
    assert out.shape == (60, 40, 3)


def test_empty_folder_is_exit_2(tmp_path):
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(cli, ["run", str(tmp_path / "empty"), "--workdir", str(tmp_path / "w"), "--until", "ingest"])
    assert res.exit_code == 2
    assert "ingest" in res.output and "no photos" in res.output


def test_two_images_is_exit_2(tmp_path):
    photos = _folder(tmp_path / "two", n=2)
    res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(tmp_path / "w"), "--until", "ingest"])
    assert res.exit_code == 2
    assert "ingest" in res.output and "at least 3" in res.output


def test_missing_folder_is_exit_2(tmp_path):
    res = CliRunner().invoke(cli, ["run", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "does not exist" in res.output


def test_bad_files_are_skipped_and_reported(tmp_path):
    photos = _folder(tmp_path / "p", n=3)
    (photos / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    (photos / "notes.txt").write_text("not a photo")
    (photos / "copy.jpg").write_bytes((photos / "img_00.jpg").read_bytes())
    rgb16 = (np.random.default_rng(5).random((48, 64, 3)) * 65535).astype(np.uint16)
    cv2.imwrite(str(photos / "deep.png"), rgb16)
    manifest, art = _ingest(photos, tmp_path / "w")
    names = [e["source"] for e in manifest["images"]]
    # sorted names: copy.jpg comes first and is kept; img_00.jpg is its duplicate
    assert names == ["copy.jpg", "deep.png", "img_01.jpg", "img_02.jpg"]
    assert manifest["unreadable"][0][0] == "broken.jpg"
    assert manifest["duplicates"] == [["img_00.jpg", "copy.jpg"]]
    assert any("broken.jpg" in w for w in art.meta["warnings"])
    assert all(not n.endswith(".txt") for n in names)
    for e in manifest["images"]:
        im = cv2.imread(str(art.file("images/" + e["name"])), cv2.IMREAD_UNCHANGED)
        assert im.dtype == np.uint8 and im.shape == (48, 64, 3)


def test_path_with_spaces_and_non_ascii(tmp_path):
    photos = _folder(tmp_path / "my phötos — été 2026", n=3)
    manifest, _ = _ingest(photos, tmp_path / "wörk dir")
    assert len(manifest["images"]) == 3


def test_max_size_and_mixed_sizes(tmp_path):
    photos = _folder(tmp_path / "p", n=3)
    Image.fromarray(_photo(9, w=100, h=30)).save(photos / "wide.png")
    cfg = build_config(None, (), {("ingest", "max_size"): 50})
    _, arts = run_pipeline(photos, tmp_path / "w", cfg, until="ingest", show_progress=False)
    manifest = json.loads(arts["ingest"].file("manifest.json").read_text())
    sizes = {e["source"]: (e["width"], e["height"]) for e in manifest["images"]}
    assert sizes["wide.png"] == (50, 15) and sizes["img_00.jpg"] == (50, 38)


def test_renamed_folder_reuses_ingest(tmp_path):
    photos = _folder(tmp_path / "a", n=3)
    wd = tmp_path / "w"
    r1, _ = run_pipeline(photos, wd, build_config(None, (), {}), until="ingest", show_progress=False)
    photos.rename(tmp_path / "b")
    r2, _ = run_pipeline(tmp_path / "b", wd, build_config(None, (), {}), until="ingest", show_progress=False)
    assert r1[0].key == r2[0].key and r2[0].computed is False


def test_workdir_inside_photos_is_refused(tmp_path):
    photos = _folder(tmp_path / "p", n=3)
    res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(photos / "work"), "--until", "ingest"])
    assert res.exit_code == 2 and "inside the photo folder" in res.output


def test_unknown_method_says_which_exist(tmp_path):
    photos = _folder(tmp_path / "p", n=3)
    res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(tmp_path / "w"), "--method", "future"])
    assert res.exit_code == 2
    assert "unknown method 'future'" in res.output and "gs" in res.output and "planar" in res.output
