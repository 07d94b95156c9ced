import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from pipeline.geometry.camera import Camera, camera_from_opengl_c2w, depth_percentiles, intrinsics, look_at, opengl_c2w
from pipeline.geometry.transforms import is_rotation, matrix_from_quat, quat_from_matrix, rotation_angle_deg, umeyama


def _camera(seed=0):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(size=3)
    return Camera(intrinsics(500, 480, 320.5, 240.25), R, t, 640, 480, "c")


def test_project_unproject_roundtrip():
    cam = _camera()
    rng = np.random.default_rng(1)
    uv = rng.uniform([0, 0], [640, 480], size=(100, 2))
    depth = rng.uniform(0.5, 10, 100)
    pts = cam.unproject(uv, depth)
    uv2, z = cam.project(pts)
    assert np.allclose(uv, uv2, atol=1e-8)
    assert np.allclose(z, depth)


def test_depth_percentiles_of_points_in_front():
    cam = _camera()
    rng = np.random.default_rng(2)
    depth = np.linspace(1, 100, 1000)
    pts = cam.unproject(rng.uniform([0, 0], [640, 480], size=(1000, 2)), depth)
    behind = cam.center - 5 * cam.forward + rng.normal(scale=0.1, size=(50, 3))  # behind the camera
    lo, hi = depth_percentiles(cam, np.concatenate([pts, behind]))
    assert lo == pytest.approx(np.percentile(depth, 1)) and hi == pytest.approx(np.percentile(depth, 99))
    assert depth_percentiles(cam, pts[:9]) is None and depth_percentiles(cam, behind) is None


def test_pixel_centre_convention():
    # COLMAP: the centre of the top-left pixel is at (0.5, 0.5)
    cam = Camera(intrinsics(100, 100, 2.0, 2.0), np.eye(3), np.zeros(3), 4, 4)
    rays = cam.pixel_rays()
    assert np.allclose(rays[0, 0], [(0.5 - 2) / 100, (0.5 - 2) / 100, 1])
    uv, _ = cam.project(rays[1, 2][None] * 3.0)
    assert np.allclose(uv[0], [2.5, 1.5])


def test_camera_centre_and_matrices():
    cam = _camera(3)
    assert np.allclose(cam.world_to_camera @ np.append(cam.center, 1), [0, 0, 0, 1])
    assert np.allclose(cam.world_to_camera @ cam.camera_to_world, np.eye(4))
    again = Camera.from_camera_to_world(cam.camera_to_world, cam.K, cam.width, cam.height)
    assert np.allclose(again.R, cam.R) and np.allclose(again.t, cam.t)


def test_opengl_conversion_roundtrip():
    cam = _camera(4)
    gl = opengl_c2w(cam)
    # OpenGL camera looks along -z: the third column is minus the viewing direction
    assert np.allclose(gl[:3, 2], -cam.forward)
    back = camera_from_opengl_c2w(gl, cam.K, cam.width, cam.height)
    assert np.allclose(back.R, cam.R) and np.allclose(back.t, cam.t)


def test_look_at_points_the_camera():
    eye, target = np.array([1.0, -4.0, 1.5]), np.array([0.0, 0.5, 0.3])
    R = look_at(eye, target, np.array([0, 0, 1.0]))
    assert is_rotation(R)
    cam = Camera(intrinsics(100, 100, 50, 50), R, -R @ eye, 100, 100)
    uv, z = cam.project(target[None])
    assert np.allclose(uv[0], [50, 50]) and z[0] > 0
    # world up appears upward in the image (smaller v)
    uv_up, _ = cam.project((target + [0, 0, 0.5])[None])
    assert uv_up[0, 1] < 50
    with pytest.raises(ValueError):
        look_at(np.zeros(3), np.array([0, 0, 1.0]), np.array([0, 0, 1.0]))


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    scale=st.floats(0.01, 100.0),
    n=st.integers(3, 40),
)
def test_umeyama_recovers_similarity(seed, scale, n):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * 3
    if np.linalg.svd(src - src.mean(0), compute_uv=False)[1] < 1e-3:
        return  # (near-)collinear draws have no unique rotation
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(size=3) * 10
    dst = scale * src @ R.T + t
    sim = umeyama(src, dst)
    assert np.isclose(sim.scale, scale, rtol=1e-6)
    assert rotation_angle_deg(sim.R, R) < 1e-5
    assert np.allclose(sim.apply(src), dst, atol=1e-6 * max(1, scale) * 10)


def test_umeyama_rejects_degenerate():
    with pytest.raises(ValueError):
        umeyama(np.zeros((5, 3)), np.zeros((5, 3)))
    line = np.outer(np.arange(5.0), [1, 2, 3])
    with pytest.raises(ValueError):
        umeyama(line, line)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_quaternion_roundtrip(seed):
    R = Rotation.random(random_state=seed).as_matrix()
    q = quat_from_matrix(R)
    assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1)
    assert np.allclose(matrix_from_quat(q), R, atol=1e-10)


def test_rotation_angle():
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    assert np.isclose(rotation_angle_deg(np.eye(3), R), 30)
    assert not is_rotation(np.diag([1, 1, -1.0]))


def test_in_frame_keeps_points_in_front_and_inside_the_image():
    cam = Camera(intrinsics(100.0, 100.0, 50.0, 40.0), np.eye(3), np.zeros(3), 100, 80)
    pts = np.array([[0.0, 0, 2], [0.0, 0, -2], [1.5, 0, 2], [-0.999, -0.799, 2], [0.0, 0.8, 2], [0.0, 0, 0]])
    uv, z = cam.project(pts)
    # centre; behind; u = 125 > width; u, v just inside the top-left corner; v = 80 = height; on the camera
    assert cam.in_frame(uv, z).tolist() == [True, False, False, True, False, False]


@given(st.floats(0.001, 0.2), st.integers(0, 10_000))
@settings(max_examples=30, deadline=None)
def test_rotation_angle_of_small_turns_survives_rounding(angle_deg, seed):
    # rotations written to 6 digits (Strecha's ground truth) are off orthonormal by ~1e-6;
    # the angle between two of them must still come out to the small angle between them
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    Ra = Rotation.random(random_state=seed).as_matrix()
    axis = rng.normal(size=3)
    Rb = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix() @ Ra
    Ra6, Rb6 = np.round(Ra, 6), np.round(Rb, 6)
    assert rotation_angle_deg(Ra6, Rb6) == pytest.approx(angle_deg, abs=2e-4)
    assert rotation_angle_deg(Rb, Rb) == 0.0


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.5, 5.0))
def test_sampson_distance_is_zero_on_true_matches_and_the_offset_across_the_epipolar_line(seed, offset_px):
    from pipeline.geometry.epipolar import essential_matrix, fundamental_matrix, sampson_distance

    rng = np.random.default_rng(seed)
    K = intrinsics(500.0, 500.0, 320.0, 240.0)
    Ra, Rb = Rotation.random(2, random_state=seed).as_matrix()
    ta, tb = rng.normal(size=3), rng.normal(size=3)
    X = rng.normal(size=(20, 3)) * 0.5
    # points in front of both cameras: push them along each camera's optical axis
    X = X - Ra.T @ ta + Ra[2] * 4.0
    X = X[((X @ Ra.T + ta)[:, 2] > 0.5) & ((X @ Rb.T + tb)[:, 2] > 0.5)]
    if len(X) < 3:
        return
    ya, yb = X @ Ra.T + ta, X @ Rb.T + tb
    na, nb = ya[:, :2] / ya[:, 2:], yb[:, :2] / yb[:, 2:]
    xa, xb = na * 500.0 + [320.0, 240.0], nb * 500.0 + [320.0, 240.0]
    F = fundamental_matrix(K, Ra, ta, K, Rb, tb)
    E = essential_matrix(Ra, ta, Rb, tb)
    assert np.all(sampson_distance(F, xa, xb) < 1e-6 * (1 + np.abs(xa).max()))
    assert np.all(sampson_distance(E, na, nb) < 1e-9 * (1 + np.abs(na).max()))
    # a point of b moved d pixels across its epipolar line: the Sampson distance shares
    # that residual between both images, so it is positive and at most d
    line = np.c_[xa, np.ones(len(xa))] @ F.T
    normal = line[:, :2] / np.linalg.norm(line[:, :2], axis=1, keepdims=True)
    d = sampson_distance(F, xa, xb + offset_px * normal)
    assert np.all(d <= offset_px * (1 + 1e-6)) and np.all(d > 0)
    # the same distance in pixels from E through the focal length, for one focal
    d_e = sampson_distance(E, na, (xb + offset_px * normal - [320.0, 240.0]) / 500.0) * 500.0
    assert np.allclose(d, d_e, rtol=1e-6, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.1, 10.0))
def test_a_camera_moved_with_the_scene_sees_each_point_at_the_same_pixel(seed, scale):
    from pipeline.geometry.transforms import Sim3

    rng = np.random.default_rng(seed)
    cam = Camera(intrinsics(300.0, 300.0, 160.0, 120.0), Rotation.random(random_state=seed).as_matrix(), rng.normal(size=3), 320, 240, "c")
    sim = Sim3(scale, Rotation.random(random_state=seed + 1).as_matrix(), rng.normal(size=3) * 5)
    X = cam.unproject(rng.uniform([0, 0], [320, 240], size=(10, 2)), rng.uniform(1, 5, 10))
    moved = sim.apply_to_camera(cam)
    uv, z = cam.project(X)
    uv2, z2 = moved.project(sim.apply(X))
    assert np.allclose(uv, uv2, atol=1e-6) and np.allclose(z2, scale * z, rtol=1e-9)
    assert moved.name == "c" and np.array_equal(moved.K, cam.K)
