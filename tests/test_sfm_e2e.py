"""End to end through sfm on a small synthetic capture: accuracy, cache behaviour, failure paths."""

import json
import shutil
import signal
import subprocess
import time

import numpy as np
from click.testing import CliRunner

from conftest import ibr_cmd
from pipeline.core.cache import Cache, WorkdirLock
from pipeline.cli import cli
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline
from pipeline.io.colmap import model_cameras
from pipeline.eval.poses import load_gt_cameras, pose_errors


def _cfg(*sets):
    return build_config(None, tuple(sets), {})


def _sfm_dir(wd, records):
    key = next(r.key for r in records if r.stage == "sfm")
    return Cache(wd).path("sfm", key)


def test_small_capture_registers_accurately(small_run):
    photos, wd, records = small_run
    cams = model_cameras(_sfm_dir(wd, records) / "sparse" / "0")
    err = pose_errors(cams, load_gt_cameras(photos / "ground_truth_cameras.json"))
    assert err["registered"] == err["total"] == 12
    assert err["median_rotation_deg"] < 0.2
    assert err["median_center_error_rel"] < 0.005
    sfm = _sfm_dir(wd, records)
    for rel in ("sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin", "raw_sparse/0/images.bin", "scene.json", "transforms.json"):
        assert (sfm / rel).is_file(), rel
    tj = json.loads((sfm / "transforms.json").read_text())
    assert len(tj["frames"]) == 12 and all(len(f["transform_matrix"]) == 4 for f in tj["frames"])
    assert len(list((sfm / "images").iterdir())) == 12
    look = json.loads((sfm / "report.json").read_text())["look_alike"]
    assert look["pairs_checked"] > 0 and look["conflicts"] == []  # nearby photos agree


def test_run_json_and_no_change_rerun(small_run):
    photos, wd, first = small_run
    doc = json.loads((wd / "out" / "run.json").read_text())
    assert [s["stage"] for s in doc["stages"]] == ["ingest", "sfm"]
    assert doc["config"]["params"]["sfm"]["matcher"] == "auto"
    again, _ = run_pipeline(photos, wd, _cfg(), until="sfm", show_progress=False)
    assert [r.computed for r in again] == [False, False]
    assert [r.key for r in again] == [r.key for r in first]
    doc = json.loads((wd / "out" / "run.json").read_text())
    assert [s["computed"] for s in doc["stages"]] == [False, False]


def test_changed_sfm_parameter_reruns_only_sfm(small_run, tmp_path):
    photos, wd, first = small_run
    wd2 = tmp_path / "w"
    shutil.copytree(wd, wd2)
    recs, _ = run_pipeline(photos, wd2, _cfg("sfm.photo_max_size=200"), until="sfm", show_progress=False)
    assert [r.computed for r in recs] == [False, True]
    assert recs[0].key == first[0].key and recs[1].key != first[1].key
    # the undistorted photos are stored at 200 px with their cameras scaled: 320x240 -> 200x150
    full = {c.name: c for c in model_cameras(_sfm_dir(wd, first) / "sparse" / "0")}
    small = model_cameras(_sfm_dir(wd2, recs) / "sparse" / "0")
    assert len(small) == len(full) == 12
    import cv2

    for c in small:
        f = full[c.name]
        assert max(c.width, c.height) == 200 and abs(c.width / c.height - f.width / f.height) < 0.02
        assert cv2.imread(str(_sfm_dir(wd2, recs) / "images" / c.name)).shape[:2] == (c.height, c.width)
        assert np.allclose(c.K[0, 0] / f.K[0, 0], c.width / f.width, rtol=0.01)
        assert np.allclose(c.K[:2, 2] / f.K[:2, 2], c.width / f.width, rtol=0.01)


def test_status_detects_a_changed_artifact_and_run_recomputes(small_run, tmp_path):
    photos, wd, first = small_run
    wd2 = tmp_path / "w"
    shutil.copytree(wd, wd2)
    res = CliRunner().invoke(cli, ["status", str(wd2), "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.output)["stages"]
    assert [r["cached"] for r in rows] == [True, True] and rows[1]["size"] > 0
    scene = _sfm_dir(wd2, first) / "scene.json"
    scene.write_text(scene.read_text().replace("center", "centre"))
    rows = json.loads(CliRunner().invoke(cli, ["status", str(wd2), "--json"]).output)["stages"]
    assert rows[1]["state"] == "corrupt" and "scene.json" in rows[1]["detail"]
    recs, _ = run_pipeline(photos, wd2, _cfg(), until="sfm", show_progress=False)
    assert [r.computed for r in recs] == [False, True]
    assert "center" in scene.read_text()


def test_locked_workdir_is_refused(small_run, tmp_path):
    photos, wd, _ = small_run
    with WorkdirLock(wd):
        res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(wd), "--until", "sfm"])
    assert res.exit_code == 2
    assert "in use by another ibr run" in res.output


def test_kill_during_sfm_leaves_no_trusted_artifact(small_run, tmp_path):
    photos, wd, first = small_run
    wd2 = tmp_path / "w"
    proc = subprocess.Popen(ibr_cmd("run", photos, "--workdir", wd2, "--until", "sfm"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    sfm_dir = wd2 / "cache" / "sfm"
    deadline = time.time() + 120
    while time.time() < deadline and not (sfm_dir.is_dir() and any(sfm_dir.glob(".tmp-*"))):
        time.sleep(0.05)
    time.sleep(1.0)  # well inside feature extraction / matching
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert any(sfm_dir.glob(".tmp-*")), "the kill should have interrupted sfm"
    assert not [d for d in sfm_dir.iterdir() if not d.name.startswith(".")], "no published sfm artifact"
    recs, _ = run_pipeline(photos, wd2, _cfg(), until="sfm", show_progress=False)
    assert [r.computed for r in recs] == [False, True]
    assert [r.key for r in recs] == [r.key for r in first]
    assert not any(sfm_dir.glob(".tmp-*"))
    a = {c.name: c for c in model_cameras(_sfm_dir(wd2, recs) / "sparse" / "0")}
    b = {c.name: c for c in model_cameras(_sfm_dir(wd, first) / "sparse" / "0")}
    assert a.keys() == b.keys()
    # pycolmap is not bit-deterministic between two runs in one process (seeds fixed, even
    # with mapping on one thread): on this 12-view capture poses differ by up to ~0.1 deg,
    # within its 0.4 deg error against the truth, and a run can come out in a frame turned
    # by a degree or more (the gauge). The resumed run must be as good a reconstruction as
    # the uninterrupted one, and agree with it to that jitter once aligned onto it.
    from pipeline.geometry.transforms import rotation_angle_deg, umeyama

    gt = load_gt_cameras(photos / "ground_truth_cameras.json")
    err_a, err_b = pose_errors(list(a.values()), gt), pose_errors(list(b.values()), gt)
    assert err_a["registered"] == err_b["registered"] == 12
    assert abs(err_a["median_rotation_deg"] - err_b["median_rotation_deg"]) < 0.1
    names = sorted(a)
    sim = umeyama(np.array([a[n].center for n in names]), np.array([b[n].center for n in names]))
    extent = np.ptp(np.array([c.center for c in b.values()]), axis=0).max()
    for n in names:
        assert rotation_angle_deg(a[n].R @ sim.R.T, b[n].R) < 0.25
        assert np.linalg.norm(sim.apply(a[n].center[None])[0] - b[n].center) < 5e-3 * extent


def test_colmap_project_is_imported(small_run, tmp_path):
    photos, wd, first = small_run
    sfm = _sfm_dir(wd, first)
    proj = tmp_path / "colmap project"
    shutil.copytree(Cache(wd).path("ingest", first[0].key) / "images", proj / "images")
    shutil.copytree(sfm / "raw_sparse" / "0", proj / "sparse" / "0")
    recs, arts = run_pipeline(proj, tmp_path / "w", _cfg(), until="sfm", show_progress=False)
    assert json.loads(arts["sfm"].file("report.json").read_text())["matcher"] == "imported"
    a = {c.name: c for c in model_cameras(arts["sfm"].file("sparse/0"))}
    b = {c.name: c for c in model_cameras(sfm / "sparse" / "0")}
    assert a.keys() == b.keys()
    for n in a:
        assert np.allclose(a[n].R, b[n].R, atol=1e-9)


def test_half_the_photos_from_another_scene(tmp_path, small_capture):
    from sample_data_gen import generate

    other = generate(tmp_path / "other", views=6, novel=0, width=320, height=240, seed=7)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for i, p in enumerate(sorted((small_capture / "images").iterdir())[:6]):
        shutil.copy(p, mixed / f"a_{i}.png")
    for i, p in enumerate(sorted((other / "images").iterdir())):
        # the other scene: a different seed gives other textures; flip it for good measure
        import cv2

        cv2.imwrite(str(mixed / f"b_{i}.png"), cv2.flip(cv2.imread(str(p)), 1))
    res = CliRunner().invoke(cli, ["run", str(mixed), "--workdir", str(tmp_path / "w"), "--until", "sfm"])
    assert res.exit_code in (0, 2), res.output
    if res.exit_code == 0:
        assert "not registered" in res.output and "under 80 %" in res.output
    else:
        assert "could be registered" in res.output or "no model" in res.output
