"""The 3D viewer and its camera-path editor (issue 18)."""

from __future__ import annotations

import json
import shutil
import socket
import urllib.request

import numpy as np
import pytest
from click.testing import CliRunner

from browser import live_screenshot
from pipeline.cli import cli
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline

FAST = ("path.duration=1.5", "path.fps=8")


@pytest.fixture(scope="module")
def planar_workdir(small_run, tmp_path_factory):
    photos, wd0, _ = small_run
    wd = tmp_path_factory.mktemp("viewer") / "w"
    shutil.copytree(wd0, wd)
    run_pipeline(photos, wd, build_config(None, FAST, {("run", "method"): "planar"}), show_progress=False)
    return photos, wd


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _shows_a_scene(img: np.ndarray) -> bool:
    """The page is not blank and the left part of the canvas, away from the GUI panel,
    has colour: the scene, not only the panel."""
    canvas = img[150:, : img.shape[1] * 2 // 3]
    return img.std() > 15 and (np.abs(canvas.astype(int) - 255).sum(axis=2) > 60).mean() > 0.05


def test_the_viewer_serves_the_scene_and_stops_cleanly(planar_workdir, tmp_path):
    from pipeline.viewer.server import Viewer

    _, wd = planar_workdir
    port = _free_port()
    viewer = Viewer(wd, port=port)
    try:
        assert viewer.shown["cameras"] == 12 and viewer.shown["proxy"] == "planar" and viewer.shown["path_frames"] == 12
        assert viewer.shown["points"] > 100
        with urllib.request.urlopen(viewer.url, timeout=10) as r:
            assert r.status == 200 and b"<html" in r.read(2000).lower()
        # the page draws once its websocket has delivered the scene: on a busy machine, late
        img = live_screenshot(viewer.url, tmp_path / "viewer.png", tmp_path / "profile", ready=_shows_a_scene,
                              extra=("--use-gl=swiftshader", "--enable-unsafe-swiftshader"))
        assert img is not None and img.std() > 15, "the viewer's page is blank"
        assert _shows_a_scene(img), "the viewer's canvas shows no scene, only the panel"
    finally:
        viewer.stop()
    import time

    deadline = time.time() + 10
    while True:  # nothing listens on the port once stopped
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
        except OSError:
            break
        assert time.time() < deadline, "the viewer still answers after stop()"
        time.sleep(0.2)


def test_a_path_made_in_the_editor_round_trips_into_the_path_stage(planar_workdir):
    from pipeline.stages.path import load_keyframes, load_path
    from pipeline.stages.sfm import read_sfm
    from pipeline.viewer.editor import PathEditor
    from pipeline.viewer.keyframes import Keyframe

    photos, wd = planar_workdir
    _, arts = run_pipeline(photos, wd, build_config(None, FAST, {("run", "method"): "planar"}), until="sfm", show_progress=False)
    cams = read_sfm(arts["sfm"]).cameras
    editor = PathEditor(wd)
    for c in (cams[0], cams[6], cams[11], cams[3]):  # views as the viewer reports them: centre, c2w quaternion, fov
        kf = Keyframe(c.camera_to_world, c.fov_y_deg)
        editor.add(Keyframe.from_view(kf.position, kf.wxyz, np.radians(c.fov_y_deg)))
    editor.move(3, -2)  # the fourth keyframe becomes the second
    editor.delete(2)
    expect = [cams[0], cams[3], cams[11]]
    saved = editor.save()
    c2w, fovs = load_keyframes(saved)
    assert len(c2w) == 3
    for m, c in zip(c2w, expect):
        assert np.allclose(m, c.camera_to_world, atol=1e-9)
    assert np.allclose(fovs, [c.fov_y_deg for c in expect])
    mp4 = editor.render(duration=1.0, fps=6)
    assert mp4.is_file()
    doc = json.loads((wd / "out" / "run.json").read_text())
    key = next(s["key"] for s in doc["stages"] if s["stage"] == "path")
    from pipeline.core.cache import Cache

    path_cams, info = load_path(Cache(wd).load("path", key))
    assert info["kind"] == "file" and len(path_cams) == 6
    assert np.allclose(path_cams[0].center, expect[0].center, atol=1e-6) and np.allclose(path_cams[-1].center, expect[-1].center, atol=1e-6)
    from pipeline.io.video import read_frames

    meta, frames = read_frames(mp4)
    assert len(list(frames)) == 6


def test_a_workdir_with_no_run_is_refused(tmp_path):
    (tmp_path / "w" / "cache").mkdir(parents=True)
    res = CliRunner().invoke(cli, ["view", str(tmp_path / "w"), "--port", "0"])
    assert res.exit_code == 2 and "no run here yet" in res.output
