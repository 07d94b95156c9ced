"""The sfm stage's check that a sequentially matched capture is one continuous camera path."""

import numpy as np

from pipeline.geometry.camera import Camera, intrinsics, look_at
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
