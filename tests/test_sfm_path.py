"""The sfm stage's check that a sequentially matched capture is one continuous camera path,
and where such a path comes back (the loop closures matched after mending it)."""

import numpy as np

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.stages.sfm.loops import MAX_ANGLE_DEG, NEIGHBORS, loop_candidates
from pipeline.stages.sfm.mapping import path_jumps

K = intrinsics(500.0, 500.0, 320.0, 240.0)


def _orbit(angles_deg, radius=3.0):
    """Cameras on a circle round the origin, looking at it, one per angle, named in order."""
    cams = []
    for i, a in enumerate(np.radians(angles_deg)):
        eye = np.array([radius * np.cos(a), radius * np.sin(a), 1.0])
        R = look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        cams.append(Camera(K, R, -R @ eye, 640, 480, f"{i:04d}.png"))
    return cams


def test_a_smooth_orbit_has_no_jumps():
    assert path_jumps(_orbit(np.arange(0, 600, 9.0))) == []  # nearly two turns, 9 deg a frame


def test_the_rest_of_the_video_on_the_other_side_is_a_jump():
    angles = np.arange(0, 300, 9.0)
    angles[20:] += 180.0  # frames 20 on registered across the scene's symmetry
    jumps = path_jumps(_orbit(angles))
    assert [(a, b) for a, b, _ in jumps] == [("0019.png", "0020.png")]
    assert jumps[0][2] > 150.0


def test_a_sharp_turn_in_place_is_not_a_jump():
    # someone turning round on the spot between two photos: a big turn, no leap
    cams = _orbit(np.arange(0, 90, 9.0))
    c = cams[5]
    R = look_at(c.center, c.center + (c.center - np.zeros(3)), np.array([0.0, 0.0, 1.0]))
    cams[5] = Camera(K, R, -R @ c.center, 640, 480, c.name)
    assert path_jumps(cams) == []


def test_loop_candidates_are_where_the_path_comes_back():
    # one and a half turns at 9 deg a frame: frames 40-59 pass where frames 0-19 did
    cams = _orbit(np.arange(0, 540, 9.0))
    pairs = loop_candidates(cams, depth=3.0, gap=3)
    assert pairs
    index = {c.name: i for i, c in enumerate(cams)}
    for a, b in pairs:
        i, j = index[a], index[b]
        assert i < j and j - i > 3
        # the same place on the circle, the second time round, within the angle limit
        assert abs(((j - i) * 9.0 + 180.0) % 360.0 - 180.0) <= MAX_ANGLE_DEG
    assert all(j - i >= 40 - 4 for i, j in ((index[a], index[b]) for a, b in pairs))
    assert {index[a] for a, _ in pairs} >= set(range(4, 16))  # every frame of the first pass there
    per_photo = np.bincount([index[n] for pair in pairs for n in pair], minlength=len(cams))
    assert per_photo.max() <= 2 * NEIGHBORS


def test_a_path_that_never_comes_back_has_no_loop_candidates():
    cams = _orbit(np.arange(0, 270, 9.0))  # three quarters of a turn
    assert loop_candidates(cams, depth=3.0, gap=3) == []


def test_verified_matches_yields_the_pairs_asked_for_in_either_order(tmp_path):
    """The loop closures score only their candidate pairs: `pairs` picks them from the
    database's verified pairs whichever way round they are named, with each pair's
    matched keypoints."""
    import pycolmap

    from pipeline.stages.sfm.sides import verified_matches

    path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(path))
    cam = db.write_camera(pycolmap.Camera(model="SIMPLE_PINHOLE", width=64, height=48, params=[100, 32, 24]))
    ids = []
    for k, name in enumerate("abc"):
        ids.append(db.write_image(pycolmap.Image(name=f"{name}.png", camera_id=cam)))
        db.write_keypoints(ids[-1], np.arange(20, dtype=np.float32).reshape(10, 2) + 100 * k)
    for i, j in [(0, 1), (1, 2), (0, 2)]:
        geometry = pycolmap.TwoViewGeometry()
        geometry.inlier_matches = np.array([[0, 1], [2, 3]], np.uint32)
        db.write_two_view_geometry(ids[i], ids[j], geometry)
    db.close()
    names = {"a.png", "b.png", "c.png"}
    assert sorted((a, b) for _, _, a, b, _, _ in verified_matches(path, names)) == [("a.png", "b.png"), ("a.png", "c.png"), ("b.png", "c.png")]
    (found,) = verified_matches(path, names, {("c.png", "b.png")})
    _, _, a, b, xa, xb = found
    assert (a, b) == ("b.png", "c.png")
    np.testing.assert_array_equal(xa, [[100, 101], [104, 105]])  # keypoints 0 and 2 of b
    np.testing.assert_array_equal(xb, [[202, 203], [206, 207]])  # keypoints 1 and 3 of c
    assert list(verified_matches(path, {"a.png", "b.png"}, {("b.png", "c.png")})) == []
