"""The report (issue 18): every run that renders writes out/report.html; each method keeps
its outputs in out/<method>/; `ibr report` rewrites the page; the page plays its video in
a real browser with no script errors."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from browser import dump_dom, screenshot
from pipeline.cli import cli
from pipeline.core import registry
from pipeline.core.cache import Cache
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline

FAST = ("path.duration=1.5", "path.fps=8")


@pytest.fixture(scope="module")
def two_methods(small_run, tmp_path_factory):
    """The small capture with planar and the tests' point-splat method, both evaluated."""
    from test_methods import POINTS

    photos, wd0, _ = small_run
    wd = tmp_path_factory.mktemp("report") / "w"
    shutil.copytree(wd0, wd)
    registry.register(POINTS)
    try:
        for m in ("planar", "points"):
            res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(wd), "--method", m, "--eval", *sum((["--set", s] for s in FAST), [])])
            assert res.exit_code == 0, res.output
    finally:
        registry.unregister("points")
    return photos, wd


def test_each_method_keeps_its_outputs_and_the_report_lists_both(two_methods):
    photos, wd = two_methods
    out = wd / "out"
    for m in ("planar", "points"):
        assert (out / m / "flythrough.mp4").stat().st_size > 1000
        assert json.loads((out / m / "metrics.json").read_text())["method"] == m
        assert len(list((out / m / "eval").glob("heldout_*.png"))) == 2
        assert json.loads((out / m / "run.json").read_text())["config"]["method"] == m
    assert (out / "planar" / "planes.json").is_file(), "a proxy's export goes to its method's folder"
    assert (out / "flythrough.mp4").read_bytes() == (out / "points" / "flythrough.mp4").read_bytes(), "the top level holds the latest"
    assert (out / "planar" / "flythrough.mp4").read_bytes() != (out / "points" / "flythrough.mp4").read_bytes()
    page = (out / "report.html").read_text()
    for text in ('id="planar"', 'id="points"', "Cameras and fly-through", "<svg", "photo | render | error", "Effective configuration",
                 'src="planar/flythrough.mp4"', "Fit of the training views"):
        assert text in page, text
    for stem in ("view_000", "view_008"):
        for tag in ("photo", "render", "error"):
            assert (out / "planar" / "report_files" / f"{stem}_{tag}.jpg").is_file()


def test_the_camera_map_draws_the_path_stage_cameras(two_methods):
    from pipeline.report.data import camera_map, method_runs
    from pipeline.stages.path import load_path
    from pipeline.stages.sfm import read_sfm
    from pipeline.stages.split import read_split

    _, wd = two_methods
    run = next(r for r in method_runs(wd) if r.method == "planar")
    sfm = read_sfm(run.artifacts["sfm"])
    path_cams, _ = load_path(run.artifacts["path"])
    cmap = camera_map(sfm, read_split(run.artifacts["split"]), path_cams)
    M = sfm.frame.normalized_from_world
    expect = np.array([M[:3, :3] @ c.center + M[:3, 3] for c in path_cams])
    assert cmap.path.shape == (len(path_cams), 3) and np.allclose(cmap.path, expect)
    assert len(cmap.train) == 10 and len(cmap.test) == 2
    assert np.allclose(np.linalg.norm(cmap.train_dirs, axis=1), 1.0)
    assert Cache(wd).entries(), "reading the report's data computes nothing"


def test_ibr_report_rewrites_the_page_without_computing(two_methods, tmp_path):
    _, wd = two_methods
    before = sorted((a.stage, a.key) for a in Cache(wd).entries())
    (wd / "out" / "report.html").unlink()
    res = CliRunner().invoke(cli, ["report", str(wd)])
    assert res.exit_code == 0 and (wd / "out" / "report.html").is_file()
    after = sorted((a.stage, a.key) for a in Cache(wd).entries())
    assert before == after
    empty = tmp_path / "empty"
    (empty / "cache").mkdir(parents=True)
    res = CliRunner().invoke(cli, ["report", str(empty)])
    assert res.exit_code == 2 and "no method has run here" in res.output


@pytest.mark.slow
def test_the_report_plays_its_video_in_chromium(two_methods, tmp_path):
    _, wd = two_methods
    url = (wd / "out" / "report.html").resolve().as_uri()
    dom, log = dump_dom(url, tmp_path / "profile")
    assert dom.count('data-state="canplay"') == 2, "both videos reach a playable state"
    assert "data-errors" not in dom, "no script error on the page"
    console_errors = [line for line in log.splitlines() if "CONSOLE" in line and ("Uncaught" in line or "Error" in line)]
    assert not console_errors, console_errors
    shot = screenshot(url, tmp_path / "report.png", tmp_path / "profile2")
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[0] >= 1000 and img.std() > 20, "the screenshot shows the page, not a blank"
