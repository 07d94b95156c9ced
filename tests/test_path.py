"""Camera paths: smoothness bounds and the failure paths of the first-MP4 issue."""

import json

import numpy as np
import pytest

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.core.errors import InputError
from pipeline.geometry.transforms import is_rotation, rotation_angle_deg
from pipeline.stages.sfm import SceneFrame
from pipeline.stages.path import PathParams, interp_path, load_keyframes, loop_path, order_views, file_path

K = intrinsics(300, 300, 160, 120)
UP = np.array([0, 0, 1.0])
def scene_frame(center, radius):
    return SceneFrame(np.asarray(center, float), np.array([0, 0, 1.0]), radius, 0.0, np.eye(4))


SCENE = scene_frame([0, 0, 0.5], 4.0)


def arc_cameras(n=12, shuffle=False, jitter=0.0, seed=0):
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(n):
        a = np.radians(-50 + 100 * i / (n - 1))
        eye = np.array([4 * np.sin(a), -4 * np.cos(a), 1.5]) + rng.normal(0, jitter, 3)
        R = look_at(eye, np.array([0, 0, 0.5]), UP)
        cams.append(Camera(K, R, -R @ eye, 320, 240, f"img_{i:03d}.png"))
    if shuffle:
        perm = rng.permutation(n)
        cams = [Camera(cams[j].K, cams[j].R, cams[j].t, 320, 240, f"shuffled_{k:03d}.png") for k, j in enumerate(perm)]
    return cams


def _steps(positions, rots):
    dp = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    dr = np.array([rotation_angle_deg(rots[i], rots[i + 1]) for i in range(len(rots) - 1)])
    return dp, dr


@pytest.mark.parametrize("kind", ["interp", "orbit", "ellipse", "spiral"])
def test_frame_to_frame_jumps_are_bounded(kind):
    p = PathParams(kind=kind, duration=4, fps=30, ease=0.15)
    frames = 120
    cams = arc_cameras(jitter=0.02)
    positions, rots = interp_path(cams, frames, p) if kind == "interp" else loop_path(cams, SCENE, frames, p)
    assert positions.shape == (frames, 3) and rots.shape == (frames, 3, 3)
    assert all(is_rotation(R) for R in rots)
    dp, dr = _steps(positions, rots)
    length = dp.sum()
    # constant speed with eased ends: the fastest step is at most 1/(1 - ease) of the mean, plus slack
    assert dp.max() <= 1.15 * length / (frames - 1) / (1 - p.ease)
    assert dr.max() <= 3.0 * dr.sum() / (frames - 1) + 1e-9
    # and no frame jumps by more than a small share of the scene
    assert dp.max() < 0.05 * 8.0


def test_interp_passes_near_the_views_and_starts_at_one():
    cams = arc_cameras()
    positions, rots = interp_path(cams, 200, PathParams(smoothing=1))
    centers = np.array([c.center for c in cams])
    assert np.linalg.norm(positions[0] - centers[0]) < 1e-6
    assert np.linalg.norm(positions[-1] - centers[-1]) < 1e-6
    d = np.min(np.linalg.norm(positions[:, None] - centers[None], axis=-1), axis=0)
    assert d.max() < 0.15  # every view is passed closely


def test_ordering_name_vs_nearest_neighbour():
    cams = arc_cameras()
    assert order_views(cams) == list(range(len(cams)))
    shuffled = arc_cameras(shuffle=True)
    order = order_views(shuffled)
    centers = np.array([shuffled[i].center for i in order])
    tour = np.linalg.norm(np.diff(centers, axis=0), axis=1).sum()
    by_name = np.array([c.center for c in shuffled])
    assert tour < 0.5 * np.linalg.norm(np.diff(by_name, axis=0), axis=1).sum()


def test_same_place_cameras_pan_or_refuse():
    eye = np.array([0, -4.0, 1.5])
    cams = []
    for i, yaw in enumerate(np.linspace(-30, 30, 6)):
        target = eye + np.array([np.sin(np.radians(yaw)), np.cos(np.radians(yaw)), 0])
        R = look_at(eye, target, UP)
        cams.append(Camera(K, R, -R @ eye, 320, 240, f"p{i}.png"))
    positions, rots = interp_path(cams, 60, PathParams())
    assert np.all(np.isfinite(positions)) and np.allclose(positions, eye, atol=1e-9)
    _, dr = _steps(positions, rots)
    assert dr.sum() > 50  # it pans across the 60 degrees
    scene = scene_frame(eye, 1.0)
    with pytest.raises(InputError, match="orbit radius 0"):
        loop_path(cams, scene, 60, PathParams(kind="orbit"))
    same = [cams[0]] * 4
    with pytest.raises(InputError, match="nothing to fly through"):
        interp_path(same, 30, PathParams())


def _keyframe_file(tmp_path, entries, key="keyframes"):
    path = tmp_path / "kf.json"
    path.write_text(json.dumps({key: entries}))
    return path


def test_keyframe_file_ours_and_nerfstudio(tmp_path):
    cams = arc_cameras(4)
    ours = [{"camera_to_world": c.camera_to_world.tolist(), "fov": 45} for c in cams]
    c2w, fov = load_keyframes(_keyframe_file(tmp_path, ours))
    assert np.allclose(c2w[0], cams[0].camera_to_world) and fov[0] == 45
    gl = [{"camera_to_world": (c.camera_to_world @ np.diag([1, -1, -1, 1.0])).ravel().tolist(), "fov": 50} for c in cams]
    c2w_ns, _ = load_keyframes(_keyframe_file(tmp_path, gl, key="camera_path"))
    assert np.allclose(c2w_ns, c2w)
    positions, rots, fovs = file_path(PathParams(kind="file", file=str(_keyframe_file(tmp_path, ours))), 50)
    assert np.allclose(positions[0], cams[0].center) and np.allclose(positions[-1], cams[-1].center)
    assert np.allclose(fovs, 45)


def test_keyframe_file_failures(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        load_keyframes(bad)
    one = [{"camera_to_world": np.eye(4).tolist(), "fov": 50}]
    with pytest.raises(InputError, match="at least 2 keyframes"):
        load_keyframes(_keyframe_file(tmp_path, one))
    skew = np.eye(4)
    skew[0, 1] = 0.3
    entries = [{"camera_to_world": np.eye(4).tolist()}, {"camera_to_world": skew.tolist()}]
    with pytest.raises(InputError, match="keyframe 1: the rotation part is not orthonormal"):
        load_keyframes(_keyframe_file(tmp_path, entries))
    with pytest.raises(InputError, match="12 or 16 numbers"):
        load_keyframes(_keyframe_file(tmp_path, [{"camera_to_world": [1, 2, 3]}, {"camera_to_world": [1]}]))
    (tmp_path / "other.json").write_text(json.dumps({"frames": []}))
    with pytest.raises(InputError, match="keyframes"):
        load_keyframes(tmp_path / "other.json")
