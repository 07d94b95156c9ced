import json

import numpy as np
from click.testing import CliRunner

from pipeline.cli import cli
from sample_data_gen import generate


def test_sample_is_deterministic_and_complete(tmp_path):
    a = generate(tmp_path / "a", views=3, novel=1, width=64, height=48, seed=3)
    b = generate(tmp_path / "b", views=3, novel=1, width=64, height=48, seed=3)
    for rel in ("images/view_000.png", "images/view_002.png", "novel/images/novel_000.png", "depth/view_001.npy"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    gt = json.loads((a / "ground_truth_cameras.json").read_text())
    assert set(gt) == {"view_000.png", "view_001.png", "view_002.png"}
    for d in gt.values():
        R, t, c = np.array(d["R_world_to_cam"]), np.array(d["t_world_to_cam"]), np.array(d["center"])
        assert np.allclose(R @ c + t, 0) and d["width"] == 64
    depth = np.load(a / "depth" / "view_000.npy")
    assert depth.shape == (48, 64) and depth.dtype == np.float32 and np.all(np.isfinite(depth)) and depth.min() > 0
    assert json.loads((a / "novel" / "ground_truth_cameras.json").read_text()).keys() == {"novel_000.png"}
    c = generate(tmp_path / "c", views=3, novel=0, width=64, height=48, seed=4)
    assert (a / "images/view_000.png").read_bytes() != (c / "images/view_000.png").read_bytes()


def test_random_viewpoints_stay_inside_the_room():
    """Drawn far out to the side, a random viewpoint would sit in or behind a side wall and
    see nothing of the scene (an unregistrable photo that is the generator's fault)."""
    from sample_data_gen.scene import CAMERA_WALL_MARGIN, ROOM_HALF_WIDTH, _cameras

    train, novel = _cameras(400, 20, 64, 48, path="random", seed=3)
    xs = np.array([c.center[0] for c in train + novel])
    assert len(xs) == 420 and np.all(np.abs(xs) <= ROOM_HALF_WIDTH - CAMERA_WALL_MARGIN)
    assert np.abs(xs).max() > 2.5  # still spread out to the sides


def test_rendering_in_bands_of_rows_gives_the_same_photo(monkeypatch):
    """Large photos are rendered a band of rows at a time (memory); the bands must not show."""
    from sample_data_gen import scene

    rng = np.random.default_rng(0)
    renderer = scene.Renderer(scene._scene(np.random.default_rng(1)), scene._fractal_texture(rng, 256))
    cam = scene._cameras(3, 0, 160, 120, "arc", 0)[0][1]
    whole = renderer.render(cam)
    monkeypatch.setattr(scene, "BAND_RAYS", 5 * 160 * 7)  # 7 rows a band, the last one short
    banded = renderer.render(cam)
    assert np.array_equal(whole[0], banded[0]) and np.array_equal(whole[1], banded[1])
    assert whole[0].std() > 10 and np.isfinite(whole[1]).mean() > 0.5  # a real picture, not blank


def test_eval_poses_cli(small_run):
    photos, wd, _ = small_run
    res = CliRunner().invoke(cli, ["eval-poses", str(wd), str(photos / "ground_truth_cameras.json"), "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.output)
    assert d["registered"] == d["total"] == 12 and d["median_rotation_deg"] < 0.2
    for k in ("max_rotation_deg", "median_center_error", "median_center_error_rel"):
        assert k in d
    res = CliRunner().invoke(cli, ["eval-poses", str(wd), str(photos / "missing.json")])
    assert res.exit_code == 2


def test_status_and_clean(small_run, tmp_path):
    import shutil

    photos, wd, _ = small_run
    wd2 = tmp_path / "w"
    shutil.copytree(wd, wd2)
    res = CliRunner().invoke(cli, ["status", str(wd2)])
    assert res.exit_code == 0 and "sfm" in res.output and "ok" in res.output
    res = CliRunner().invoke(cli, ["clean", str(wd2), "--stage", "sfm"])
    assert res.exit_code == 0 and "removed 1" in res.output
    rows = json.loads(CliRunner().invoke(cli, ["status", str(wd2), "--json"]).output)["stages"]
    assert [r["cached"] for r in rows] == [True, False]
    res = CliRunner().invoke(cli, ["status", str(tmp_path / "nothing")])
    assert res.exit_code == 2
