"""The first MP4: planar proxy, path, video, evaluation and compare on the small capture."""

import json
import os
import shutil
import stat

import imageio_ffmpeg
import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli import cli
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline
from pipeline.eval.metrics import score
from pipeline.io.video import Mp4Writer

FAST = ("path.duration=1.5", "path.fps=10")


def _read_video(path):
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    frames = [np.frombuffer(f, np.uint8).reshape(meta["size"][1], meta["size"][0], 3) for f in reader]
    return meta, frames


def test_mp4_writer_streams_h264(tmp_path):
    path = tmp_path / "t.mp4"
    with Mp4Writer(path, 64, 48, 10) as w:
        for i in range(7):
            w.write(np.full((48, 64, 3), i * 30, np.uint8))
    meta, frames = _read_video(path)
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p")
    assert len(frames) == 7 and abs(int(frames[3].mean()) - 90) <= 2
    with pytest.raises(ValueError, match="even"):
        Mp4Writer(tmp_path / "odd.mp4", 63, 48, 10)


def test_scores_from_skimage():
    a = np.random.default_rng(0).random((32, 40, 3)).astype(np.float32)
    psnr, ssim = score(a, a)
    assert psnr == np.inf and np.isclose(ssim, 1.0)
    noisy = np.clip(a + np.random.default_rng(1).normal(0, 0.1, a.shape), 0, 1).astype(np.float32)
    psnr, ssim = score(noisy, a)
    mse = np.mean((noisy - a) ** 2)
    assert np.isclose(psnr, 10 * np.log10(1 / mse), atol=1e-3) and ssim < 0.99


@pytest.fixture(scope="module")
def planar_run(small_run, tmp_path_factory):
    photos, wd_sfm, _ = small_run
    wd = tmp_path_factory.mktemp("planar") / "work"
    shutil.copytree(wd_sfm, wd)
    records, arts = run_pipeline(photos, wd, build_config(None, FAST, {("run", "method"): "planar"}), with_eval=True, show_progress=False)
    return photos, wd, records, arts


def test_planar_video_and_metrics(planar_run):
    photos, wd, records, arts = planar_run
    assert {r.stage: r.computed for r in records}["sfm"] is False  # reused from the sfm run
    meta, frames = _read_video(wd / "out" / "flythrough.mp4")
    assert meta["codec"] == "h264" and len(frames) == 15
    assert meta["size"][0] % 2 == 0 and meta["size"][1] % 2 == 0
    # frames show the scene, not the background
    assert np.mean([np.abs(f.astype(int) - 128).mean() for f in frames]) > 10
    m = json.loads((wd / "out" / "metrics.json").read_text())
    assert m["method"] == "planar"
    names = sorted(f"view_{i:03d}.png" for i in range(12))
    assert [r["name"] for r in m["heldout"]["per_image"]] == names[::8]
    assert m["novel"]["count"] == 3
    assert m["heldout"]["psnr"] > 15 and 0 < m["heldout"]["ssim"] <= 1
    assert len(list((wd / "out" / "planar" / "eval").glob("*.png"))) == 2 + 3


def test_no_change_rerun_with_eval_computes_nothing(planar_run):
    photos, wd, first, _ = planar_run
    again, _ = run_pipeline(photos, wd, build_config(None, FAST, {("run", "method"): "planar"}), with_eval=True, show_progress=False)
    assert not any(r.computed for r in again)
    assert [r.key for r in again] == [r.key for r in first]


def test_heldout_views_are_not_used_by_the_proxy(planar_run):
    _, _, _, arts = planar_run
    planes = json.loads(arts["planar"].file("planes.json").read_text())["views"]
    held = {"view_000.png", "view_008.png"}
    assert held.isdisjoint(v["name"] for v in planes) and len(planes) == 10


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_unwritable_output_folder_is_a_clear_error(planar_run):
    photos, wd, _, _ = planar_run
    out = wd / "out"
    out.chmod(stat.S_IRUSR | stat.S_IXUSR)
    try:
        res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(wd), "--method", "planar", *sum([["--set", s] for s in FAST], [])])
    finally:
        out.chmod(0o755)
    assert res.exit_code == 2 and "cannot write" in res.output and "cache is intact" in res.output


def test_output_path_that_is_a_file_is_a_clear_error(planar_run, tmp_path):
    photos, wd, _, _ = planar_run
    wd2 = tmp_path / "w"
    shutil.copytree(wd, wd2)
    shutil.rmtree(wd2 / "out")
    (wd2 / "out").write_text("a file where the output folder should be")
    res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(wd2), "--method", "planar", *sum([["--set", s] for s in FAST], [])])
    assert res.exit_code == 2 and "cannot write" in res.output and "cache is intact" in res.output
    res = CliRunner().invoke(cli, ["status", str(wd2), "--json"])
    assert res.exit_code == 0 or "not an ibr workdir" in res.output
    assert all(d.is_dir() for d in (wd2 / "cache").iterdir())


def test_compare_writes_table_and_side_by_side(planar_run, tmp_path):
    photos, wd, _, _ = planar_run
    res = CliRunner().invoke(cli, ["compare", str(photos), "--methods", "planar", "--workdir", str(wd), *sum([["--set", s] for s in FAST], [])])
    assert res.exit_code == 0, res.output
    table = (wd / "out" / "compare.md").read_text()
    assert "| planar |" in table
    rows = json.loads((wd / "out" / "compare.json").read_text())
    assert rows[0]["method"] == "planar" and rows[0]["computed"] == []
    meta, frames = _read_video(wd / "out" / "compare.mp4")
    assert len(frames) == 15
    page = (wd / "out" / "compare.html").read_text()
    assert 'src="compare.mp4"' in page and "planar/report_files/view_000_render.jpg" in page and "view_000_photo.jpg" in page
