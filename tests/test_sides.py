"""Choosing each photo's side of a look-alike scene (pipeline/stages/sfm/sides.py): the
comparison at every point both photos see, the side of each photo, and the object sample
mended end to end."""

import json

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.stages.sfm.look_alike import LookAlikeOptions, PairCheck, View, check_views
from pipeline.stages.sfm.sides import SideOptions, choose_sides, model_surface, side_pairs, visible_points
from sample_data_gen.object_scene import BOX, ObjectRenderer, _camera, _prints
from test_look_alike import H, K, W, Pinhole, _view


@settings(max_examples=200, deadline=None)
@given(st.integers(4, 30), st.integers(0, 10_000))
def test_choose_sides_finds_the_planted_sides(n, seed):
    """Photos on two sides, pairs within a side under the threshold and across it above:
    the sides come back (side 0 the larger), whatever the pairs' order and weights."""
    rng = np.random.default_rng(seed)
    truth = rng.integers(0, 2, n)
    if truth.sum() * 2 > n:
        truth = 1 - truth
    names = [f"p{i}" for i in range(n)]
    edges = {(i, i + 1) for i in range(n - 1)} | {tuple(sorted(rng.choice(n, 2, replace=False))) for _ in range(2 * n)}
    pairs = []
    for i, j in edges:
        share = rng.uniform(0.0, 0.08) if truth[i] == truth[j] else rng.uniform(0.16, 0.6)
        pairs.append(PairCheck(names[i], names[j], 10.0, int(rng.integers(20, 600)), float(share)))
    rng.shuffle(pairs)
    sides = choose_sides(names, pairs, SideOptions().same_side_below)
    got = np.array([sides[m] for m in names])
    if truth.sum() * 2 == n:  # a tie: either labelling
        assert np.array_equal(got, truth) or np.array_equal(got, 1 - truth)
    else:
        assert np.array_equal(got, truth)


def test_choose_sides_leaves_agreeing_photos_on_one_side():
    names = ["a", "b", "c"]
    pairs = [PairCheck("a", "b", 5.0, 100, 0.02), PairCheck("b", "c", 5.0, 100, 0.05)]
    assert choose_sides(names, pairs, 0.12) == {"a": 0, "b": 0, "c": 0}
    assert choose_sides(["x"], [], 0.12) == {"x": 0}


def test_points_facing_away_or_behind_others_are_not_visible():
    """A camera looking at two parallel planes of points, the near one covering the left
    half of the far one: the far plane's left half is hidden, its right half seen; points
    whose surface faces away (observed only from behind) are not seen."""
    f = 300.0
    cam = View("c", np.eye(3), np.zeros(3), Pinhole(np.array([[f, 0, 160], [0, f, 120], [0, 0, 1.0]])), 320, 240,
               np.zeros(0, int), np.zeros((0, 2)))
    g = np.mgrid[-1:1:0.05, -0.7:0.7:0.05].reshape(2, -1).T
    near = np.c_[g[g[:, 0] < 0], np.full((g[:, 0] < 0).sum(), 2.0)]  # in the image: over the far plane's x < 0
    far = np.c_[g * 2.0, np.full(len(g), 4.0)]
    xyz = np.r_[near, far]
    observer = View("o", np.eye(3), np.zeros(3), cam.camera, 320, 240, np.arange(len(xyz)), np.zeros((len(xyz), 2)))
    surface = model_surface([observer], xyz, 10)
    seen, _ = visible_points(cam, surface, SideOptions(), LookAlikeOptions().depth_tolerance)
    far_seen = seen[len(near):]
    left, right = far[:, 0] < -0.3, far[:, 0] > 0.3
    assert seen[: len(near)].all()
    assert far_seen[right].mean() > 0.95 and far_seen[left].mean() < 0.05
    behind = View("b", np.diag([-1.0, 1.0, -1.0]), np.array([0.0, 0.0, 8.0]), cam.camera, 320, 240, np.zeros(0, int), np.zeros((0, 2)))
    seen_behind, _ = visible_points(behind, surface, SideOptions(), LookAlikeOptions().depth_tolerance)
    assert not seen_behind.any()  # every surface faces the observer at the origin, away from z = 8


def test_a_low_photo_of_the_other_side_fails_the_side_comparison_where_the_check_sees_nothing():
    """Low views of the box (25 deg up): `b` photographed from the opposite side, at a pose
    near `a`, its matches with `a` on the box's sides only (its view of the top, turned
    round, matches nothing), as in a folded model. The check compares only at points one
    photo observes and the other sees a surface at, and b sees none on the top: the pair is
    not judged or judged alike. The side comparison compares a's top points, which b faces,
    with b's photo, and finds it differs; a photo of a's own side does not."""
    renderer = ObjectRenderer(_prints(np.random.default_rng(0)))

    def cam(az, name):
        return _camera(np.radians(az), np.radians(25.0), 1.6, K, W, H, name)

    a, xyz = _view(renderer, cam(10.0, "a"), cam(10.0, "a"), 0, step=4)

    def pair(b_photo_az):
        b, _ = _view(renderer, cam(22.0, "b"), cam(b_photo_az, "b"), len(xyz), step=4)
        # b observes a's side points (their matches), where they show in b's view
        sides = np.flatnonzero(xyz[:, 2] < BOX[2] - 0.01)
        c = xyz[sides] @ b.R.T + b.t
        uv = c[:, :2] / c[:, 2:] * K[0, 0] + K[:2, 2]
        _, depth = renderer.render(cam(22.0, "b"))
        col, row = np.clip(uv.astype(int), 0, [W - 1, H - 1]).T
        shown = (abs(depth[row, col] - np.linalg.norm(c, axis=1)) < 0.02) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        b.point_ids, b.xy = a.point_ids[sides[shown]], uv[shown]
        return [a, b]

    same, other = pair(22.0), pair(202.0)
    bar = LookAlikeOptions().max_disagreement
    assert all(p.disagreement < bar for p in check_views(other, xyz).pairs)  # what the check cannot see
    below = SideOptions().same_side_below
    assert side_pairs(other, xyz)[0].disagreement > below
    assert side_pairs(same, xyz)[0].disagreement < below


def test_the_object_sample_is_mended(tmp_path):
    """The object sample (`ibr sample --scene object`: opposite faces alike, shuffled
    names) maps with photos on the wrong side; the stage chooses their sides, maps again,
    and the poses come out right."""
    from pipeline.core.config import build_config
    from pipeline.core.run import run_pipeline
    from pipeline.eval.poses import load_gt_cameras, pose_errors
    from pipeline.io.colmap import model_cameras
    from sample_data_gen import generate_object

    photos = generate_object(tmp_path / "obj", views=32, novel=0)
    wd = tmp_path / "w"
    records, _ = run_pipeline(photos, wd, build_config(None, (), {}), until="sfm", show_progress=False)
    sfm = wd / "cache" / "sfm" / next(r.key for r in records if r.stage == "sfm")
    look = json.loads((sfm / "report.json").read_text())["look_alike"]
    assert look["mend"]["conflicts_before"] > 0  # the first model was folded
    assert look["mend"]["rounds"][-1]["kept"] and look["conflicts"] == []
    err = pose_errors(model_cameras(sfm / "sparse" / "0"), load_gt_cameras(photos / "ground_truth_cameras.json"))
    assert err["registered"] == err["total"] == 32
    assert err["median_rotation_deg"] <= 0.1 and err["max_rotation_deg"] < 1.0


class _Model:
    def __init__(self, registered):
        self.registered = registered

    def num_reg_images(self):
        return self.registered


def _mend_with(monkeypatch, tmp_path, map_result, retry_conflicts, retry_apart=False, retry_jumps=0):
    """stage._mend_sides with its collaborators replaced: one photo on the other side, the
    mapping again returning map_result (or raising it), the check of the retry finding
    retry_conflicts conflicts, the side comparison of the retry putting b apart again
    where retry_apart; the photos in capture order, the retry's path jumping retry_jumps
    times (the first model's not at all)."""
    from pipeline.core.progress import StageProgress
    from pipeline.core.stage import StageContext
    from pipeline.stages.sfm import sides, stage
    from pipeline.stages.sfm.look_alike import LookAlikeCheck
    from pipeline.stages.sfm.params import SfmParams
    from pipeline.stages.sfm.refine import RefineOptions

    conflict = PairCheck("a", "b", 5.0, 100, 0.5)
    first = _Model(32)
    def fake_sides(model, *a, **k):  # the first model has b apart, a retry nothing (or b again)
        return ({"a": 0, "b": 1 if model is first or retry_apart else 0}, [])

    monkeypatch.setattr(sides, "sides_of_views", fake_sides)
    monkeypatch.setattr(stage, "_read_views", lambda ctx, rec, images: (rec, None))  # a model's "views" are the model
    monkeypatch.setattr(sides, "pairs_across_sides", lambda *a, **k: [(1, 2)])
    monkeypatch.setattr(sides, "drop_pairs", lambda *a, **k: None)

    def fake_map(*a, **k):
        if isinstance(map_result, Exception):
            raise map_result
        return map_result

    monkeypatch.setattr(stage, "map_database", fake_map)
    monkeypatch.setattr(stage, "refine", lambda rec, *a, **k: rec)
    monkeypatch.setattr(stage, "_jumps", lambda model: [] if model is first else [("x", "y", 180.0)] * retry_jumps)
    monkeypatch.setattr(stage, "_look_alike", lambda ctx, views: LookAlikeCheck([conflict] * retry_conflicts))
    (tmp_path / "database.db").write_bytes(b"")
    ctx = StageContext(stage="sfm", params=SfmParams(), inputs={}, out=tmp_path, progress=StageProgress("sfm", enabled=False))
    check = LookAlikeCheck([conflict] * 3)
    rec, out_check, _ = stage._mend_sides(ctx, tmp_path / "database.db", tmp_path, tmp_path, first, (first, None), check, {}, False, 32, RefineOptions(),
                                          in_capture_order=True)
    return first, rec, out_check


def test_a_mend_that_maps_nothing_keeps_the_first_model(monkeypatch, tmp_path):
    from pipeline.core.errors import InputError

    first, rec, check = _mend_with(monkeypatch, tmp_path, InputError("no model"), 0)
    assert rec is first and len(check.conflicts) == 3
    assert check.mend["rounds"] == [{"photos_moved": ["b"], "pairs_dropped": 1, "registered": 0, "kept": False}]


def test_a_mend_that_registers_fewer_photos_conflicts_as_much_or_jumps_is_not_kept(monkeypatch, tmp_path):
    first, rec, check = _mend_with(monkeypatch, tmp_path, _Model(30), 0)
    assert rec is first and not check.mend["rounds"][-1]["kept"]
    first, rec, check = _mend_with(monkeypatch, tmp_path, _Model(32), 3)
    assert rec is first and not check.mend["rounds"][-1]["kept"] and len(check.conflicts) == 3
    # the check satisfied, but the side comparison still puts as many photos apart
    first, rec, check = _mend_with(monkeypatch, tmp_path, _Model(32), 0, retry_apart=True)
    assert rec is first and not check.mend["rounds"][-1]["kept"] and check.mend["rounds"][-1]["photos_apart_after"] == 1
    # photos in capture order whose path jumps after the mend
    first, rec, check = _mend_with(monkeypatch, tmp_path, _Model(32), 0, retry_jumps=2)
    assert rec is first and not check.mend["rounds"][-1]["kept"]


def test_a_mend_with_no_conflict_left_is_kept(monkeypatch, tmp_path):
    retry = _Model(32)
    first, rec, check = _mend_with(monkeypatch, tmp_path, retry, 0)
    assert rec is retry and check.conflicts == [] and check.mend["rounds"][-1]["kept"]
    assert check.mend["conflicts_before"] == 3 and len(check.mend["rounds"]) == 1


def test_the_warning_says_what_the_mend_did():
    from pipeline.stages.sfm import stage
    from pipeline.stages.sfm.look_alike import LookAlikeCheck

    class Ctx:
        def __init__(self):
            self.warnings = []

        def warn(self, text):
            self.warnings.append(text)

    conflict = PairCheck("a.jpg", "b.jpg", 5.0, 100, 0.5)
    said = {}
    for label, mend in (("none", None), ("one side", {"conflicts_before": 1, "rounds": []}),
                        ("tried", {"conflicts_before": 1, "rounds": [{"photos_moved": ["b.jpg"], "kept": False}]})):
        ctx = Ctx()
        stage._warn_look_alike(ctx, LookAlikeCheck([conflict], mend=mend))
        said[label] = ctx.warnings[0]
    assert all("a.jpg / b.jpg" in w for w in said.values())
    assert "mapping again" not in said["none"] and "nothing was mapped again" in said["one side"]
    assert "mapping again did not remove them" in said["tried"]
    ctx = Ctx()
    stage._warn_look_alike(ctx, LookAlikeCheck([], mend={"conflicts_before": 3, "rounds": [{"photos_moved": ["b.jpg"], "kept": True}]}))
    assert ctx.warnings == []  # mended: nothing to warn about
