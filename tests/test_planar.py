import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.methods.planar import warp_kernel, warp_reference
from pipeline.methods.planar.render import blend_weights, plane_homography
from pipeline.methods.planar.stage import PlanarParams, plane_for_view, ransac_plane

K = intrinsics(300, 300, 160, 120)
UP = np.array([0, 0, 1.0])


def _cam(eye, target=(0, 0, 0)):
    R = look_at(np.asarray(eye, float), np.asarray(target, float), UP)
    return Camera(K, R, -R @ np.asarray(eye, float), 320, 240)


def test_ransac_finds_plane_among_outliers():
    rng = np.random.default_rng(0)
    n = np.array([0.2, -0.9, 0.3])
    n /= np.linalg.norm(n)
    inl = rng.uniform(-2, 2, (300, 3))
    inl -= np.outer(inl @ n - 0.7, n)  # onto n.X = 0.7
    inl += rng.normal(0, 0.002, inl.shape)
    pts = np.vstack([inl, rng.uniform(-2, 2, (150, 3))])
    fit_n, fit_d, mask = ransac_plane(pts, 0.02, 300, np.random.default_rng(1))
    assert abs(abs(fit_n @ n) - 1) < 1e-4 and abs(abs(fit_d) - 0.7) < 5e-3
    assert mask[:300].mean() > 0.97 and mask[300:].mean() < 0.2


def test_few_points_give_a_fronto_parallel_plane():
    cam = _cam([0, -5, 0])
    pts = np.array([[0, 0, 0.0], [0.1, 0.2, 0], [0.3, -0.1, 0.2]])
    v = plane_for_view(cam, pts, PlanarParams(), np.random.default_rng(0))
    assert v["kind"] == "fronto"
    n = np.array(v["normal"])
    assert np.allclose(n, -cam.forward)
    assert np.isclose(n @ cam.center + v["offset"], np.median(cam.project(pts)[1]))


def test_homography_maps_plane_points_between_views():
    src, dst = _cam([1.0, -5, 1.0]), _cam([-1.5, -4.5, 0.4])
    n = np.array([0, -1.0, 0])  # the plane y = 0.5, facing the cameras
    d = 0.5
    H, _, _ = plane_homography(src, dst, n, d)
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-1, 1, 20), np.full(20, 0.5), rng.uniform(-1, 1, 20)])
    uv_dst, _ = dst.project(pts)
    uv_src, _ = src.project(pts)
    mapped = np.column_stack([uv_dst, np.ones(20)]) @ H.T
    assert np.allclose(mapped[:, :2] / mapped[:, 2:], uv_src, atol=1e-8)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.01, 3.0), min_size=2, max_size=10), st.integers(0, 9), st.integers(2, 4))
def test_blend_weights_are_continuous(costs, which, k):
    costs = np.array(costs)
    srt = np.sort(costs)
    if len(costs) > k and srt[k] - srt[0] < 1e-3:
        return  # the k best all tie with the (k+1)-th: the one degenerate configuration
    which = which % len(costs)
    w0 = blend_weights(costs, k)
    bumped = costs.copy()
    bumped[which] += 1e-6
    w1 = blend_weights(bumped, k)
    keys = set(w0) | set(w1)
    total0, total1 = sum(w0.values()), sum(w1.values())
    # normalized weights move by a tiny amount for a tiny change of one cost
    for i in keys:
        assert abs(w0.get(i, 0) / total0 - w1.get(i, 0) / total1) < 1e-3


@pytest.mark.parametrize("eye, plane", [
    ([-1.5, -4.5, 0.4], ([0, -1.0, 0], 0.5)),  # a wall facing both cameras
    ([0.5, -4.0, 0.6], ([0, 0, 1.0], 0.3)),  # a floor below them, the horizon in the frame
])
def test_fused_warp_matches_the_numpy_warp(eye, plane):
    # the numba pass adds to the blend what the whole-array numpy and cv2.remap version
    # does; cv2.remap rounds its sample positions to 1/32 px, so the photo is smooth
    src, dst = _cam([1.0, -5, 1.0]), _cam(eye, (0, 0, 0.3))
    normal, offset = np.array(plane[0]), plane[1]
    hom, n, delta = plane_homography(src, dst, normal, offset)
    rng = np.random.default_rng(0)
    photo = cv2.GaussianBlur(rng.random((240, 320, 3)).astype(np.float32), (0, 0), 4) * 4 - 1.5
    buffers = []
    for module in (warp_kernel, warp_reference):
        acc, wsum, dsum, cover = np.ones((240, 320, 3), np.float32), np.zeros((240, 320), np.float32), np.zeros((240, 320), np.float32), np.zeros((240, 320), np.float32)
        module.accumulate_view(photo, hom, n @ np.linalg.inv(dst.K), delta, 0.7, 19.2, acc, wsum, dsum, cover)
        buffers.append((acc, wsum, dsum, cover))
    (acc, wsum, dsum, cover), (ref_acc, ref_wsum, ref_dsum, ref_cover) = buffers
    assert 0.05 < np.mean(wsum > 0) < 0.99  # part of the target sees the photo, part not
    np.testing.assert_allclose(wsum, ref_wsum, atol=1e-5)
    np.testing.assert_allclose(dsum, ref_dsum, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(cover, ref_cover, atol=1e-5)
    np.testing.assert_allclose(acc, ref_acc, atol=2e-3)
