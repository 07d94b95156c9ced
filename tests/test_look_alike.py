"""The sfm stage's look-alike check: nearby photos compared where the model says they see
the same surface, on views of the object sample's box (one print on opposite sides, an
asymmetric top)."""

import cv2
import numpy as np
import pytest

from pipeline.stages.sfm.look_alike import LookAlikeOptions, View, check_views
from sample_data_gen.object_scene import ObjectRenderer, _camera, _prints

W, H = 320, 240
K = np.array([[0.9 * W, 0, W / 2], [0, 0.9 * W, H / 2], [0, 0, 1.0]])  # as the object sample's


class Pinhole:
    """img_from_cam for a K in COLMAP's pixel convention (the renderer's)."""

    def __init__(self, K):
        self.K = K

    def img_from_cam(self, xyz):
        p = xyz @ self.K.T
        return p[:, :2] / p[:, 2:]

    def cam_from_img(self, xy):
        return (np.c_[xy, np.ones(len(xy))] @ np.linalg.inv(self.K).T)[:, :2]


@pytest.fixture(scope="module")
def renderer():
    return ObjectRenderer(_prints(np.random.default_rng(0)))


def _view(renderer, cam, photo_cam, first_id: int, step: int = 5) -> tuple[View, np.ndarray]:
    """A registered view at `cam` whose photo was taken from `photo_cam`, observing a grid
    of box points (ids from first_id); its points (M, 3) triangulated where the model puts
    them: along cam's rays at the depth the photo shows (the box looks the same turned by
    180 deg, so that is the box's depth from cam)."""
    rgb, _ = renderer.render(photo_cam)
    _, depth = renderer.render(cam)
    i, j = np.mgrid[step // 2 : H : step, step // 2 : W : step]
    d = depth[i, j]
    on = np.isfinite(d)
    xy = np.stack([j[on] + 0.5, i[on] + 0.5], axis=1).astype(float)
    rays = np.c_[xy, np.ones(len(xy))] @ np.linalg.inv(cam.K).T
    xyz = (rays * d[on][:, None] - cam.t) @ cam.R
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    ids = np.arange(first_id, first_id + len(xy))
    return View(cam.name, cam.R, cam.t, Pinhole(cam.K), W, H, ids, xy, grey, 1.0), xyz


def _cam(az_deg: float, name: str):
    return _camera(np.radians(az_deg), np.radians(60.0), 1.25, K, W, H, name)


def _check(renderer, a_az: float, b_az: float, b_photo_az: float):
    """Views a and b at azimuths a_az, b_az (degrees, 60 deg above the ground, looking down on the top),
    b's photo taken from b_photo_az."""
    a, xyz_a = _view(renderer, _cam(a_az, "a"), _cam(a_az, "a"), 0)
    b, xyz_b = _view(renderer, _cam(b_az, "b"), _cam(b_photo_az, "b"), len(xyz_a))
    return check_views([a, b], np.concatenate([xyz_a, xyz_b]))


def test_nearby_photos_of_the_same_side_agree(renderer):
    check = _check(renderer, 10.0, 25.0, 25.0)
    assert len(check.pairs) == 1 and check.pairs[0].points > 100
    assert check.pairs[0].disagreement < 0.1 and not check.conflicts


def test_a_photo_of_the_other_side_placed_nearby_conflicts(renderer):
    """The photo taken from the opposite side (az + 180 deg: the same sides, the top turned
    round) at the pose of one near `a`: the top gives it away."""
    check = _check(renderer, 10.0, 25.0, 205.0)
    assert len(check.pairs) == 1
    assert check.pairs[0].disagreement > LookAlikeOptions().max_disagreement
    assert [(c.a, c.b) for c in check.conflicts] == [("a", "b")]


def test_photos_far_apart_in_direction_are_not_compared(renderer):
    assert check_views([], np.zeros((0, 3))).pairs == []
    assert _check(renderer, 10.0, 150.0, 150.0).pairs == []  # 56 deg apart


def test_the_report_names_conflicting_pairs():
    from pipeline.report.html import _look_alike_note

    assert _look_alike_note(None) == "" and _look_alike_note({"pairs_checked": 3, "conflicts": []}) == ""
    note = _look_alike_note({"pairs_checked": 3, "conflicts": [{"photos": ["a.jpg", "<b>.jpg"], "disagreement": 0.42}]})
    assert 'class="warn"' in note and "a.jpg / &lt;b&gt;.jpg (42%)" in note


def test_the_report_says_which_photos_were_put_on_the_other_side():
    from pipeline.report.html import _look_alike_note

    mend = {"conflicts_before": 20, "rounds": [{"photos_moved": ["b.jpg", "a.jpg"], "pairs_dropped": 9, "kept": True}]}
    note = _look_alike_note({"pairs_checked": 3, "conflicts": [], "mend": mend})
    assert 'class="note"' in note and "2 photos were put on the other side" in note and "a.jpg, b.jpg" in note
    assert 'class="warn"' not in note
    tried = {"conflicts_before": 20, "rounds": [{"photos_moved": ["a.jpg"], "pairs_dropped": 9, "kept": False}]}
    note = _look_alike_note({"pairs_checked": 3, "conflicts": [{"photos": ["a.jpg", "b.jpg"], "disagreement": 0.4}], "mend": tried})
    assert 'class="warn"' in note and 'class="note"' not in note
