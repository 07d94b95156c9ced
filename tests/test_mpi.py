"""Multiplane images: plane geometry, the renderer (both kernels) against warps of the
planes and the C++ kernel against the numba one, the torch compositor of the fit against
the renderer, the fit's numba compositing and alpha priors against torch's, the plane-sweep
initialisation, the reference's surface from a depth map and a mesh, and the stage's warning
on a capture that is not forward-facing."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.methods.mpi.fit import (DEAD_LOGIT, FitOptions, MpiModel, composite, depth_on_grid, fit, photo_on_grid,
                                      plane_sweep_init, prune, seed_surface)
from pipeline.methods.mpi.planes import Mpi, PlaneGrid, plane_bounds
from pipeline.methods.mpi.priors import alpha_priors
from pipeline.methods.mpi import render_cpp
from pipeline.methods.mpi.render import CONF_FLOOR, T_MIN, MpiRenderer, _Planes, occupancy_tables, render_kernel, render_mpi
from pipeline.geometry.view_selection import spread_cameras
from pipeline.methods.mpi.stage import ReferenceSurfaces, direction_spread_deg, mesh_surface

W, H = 96, 72


def _camera(eye, target=(0.0, 0.0, 10.0), name="c") -> Camera:
    eye = np.asarray(eye, float)
    R = look_at(eye, np.asarray(target, float), np.array([0.0, -1.0, 0.0]))
    return Camera(intrinsics(80.0, 80.0, W / 2, H / 2), R, -R @ eye, W, H, name)


REF = _camera((0.0, 0.0, 0.0), name="ref")
KERNELS = ("cpp", "numba") if render_cpp.available() else ("numba",)


@pytest.fixture(params=("cpp", "numba"))
def kernels(request):
    """Each renderer kernel; the C++ one skipped where it does not build here."""
    if request.param == "cpp" and not render_cpp.available():
        pytest.skip("the C++ MPI kernel does not build on this machine (no compiler or no AVX2)")
    return request.param


@settings(max_examples=25, deadline=None)
@given(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.2, 0.2), st.integers(0, 7))
def test_homography_takes_a_plane_point_to_its_reference_pixel(dx, dy, dz, i):
    grid = PlaneGrid.around(REF, 2.0, 20.0, 8, pad=10)
    target = _camera((dx, dy, dz), (0.1, -0.1, 10.0))
    rng = np.random.default_rng(i)
    uv_ref = rng.uniform([5, 5], [grid.camera.width - 5, grid.camera.height - 5], (20, 2))
    X = grid.camera.unproject(uv_ref, np.full(20, grid.depths[i]))  # points on plane i
    uv_t, z_t = target.project(X)
    Hm = grid.homographies(target)[i]
    p = np.c_[uv_t, np.ones(20)] @ Hm.T
    np.testing.assert_allclose(p[:, :2] / p[:, 2:], uv_ref, atol=1e-6)
    num, c = grid.depth_in(target)
    np.testing.assert_allclose(num[i] / (np.c_[uv_t, np.ones(20)] @ c), z_t, rtol=1e-9)


def test_planes_uniform_in_inverse_depth_and_bounds_from_points():
    grid = PlaneGrid.around(REF, 2.0, 20.0, 5, pad=0)
    inv = 1.0 / grid.depths
    np.testing.assert_allclose(np.diff(inv), np.diff(inv)[0])
    assert grid.depths[0] == pytest.approx(2.0) and grid.depths[-1] == pytest.approx(20.0)
    rng = np.random.default_rng(0)
    pts = REF.unproject(rng.uniform([0, 0], [W, H], (500, 2)), rng.uniform(4.0, 8.0, 500))
    near, far = plane_bounds(REF, pts, margin=0.0)
    assert 4.0 <= near < 4.2 and 7.8 < far <= 8.0
    near_m, far_m = plane_bounds(REF, pts, margin=0.15)
    assert near_m < near and far_m > far
    assert plane_bounds(REF, pts[:5]) is None


def _textured_plane(grid: PlaneGrid, i: int, seed: int = 0) -> np.ndarray:
    """(D, H, W, 4) uint8 premultiplied planes: plane i opaque and textured, the rest clear."""
    rng = np.random.default_rng(seed)
    tex = cv2.GaussianBlur(rng.uniform(0, 255, (grid.camera.height, grid.camera.width, 3)).astype(np.float32), (0, 0), 2)
    planes = np.zeros((len(grid.depths), grid.camera.height, grid.camera.width, 4), np.uint8)
    planes[i, ..., :3] = np.clip(tex, 0, 255).astype(np.uint8)
    planes[i, ..., 3] = 255
    return planes


def test_render_of_one_opaque_plane_is_its_homography_warp(kernels):
    grid = PlaneGrid.around(REF, 2.0, 20.0, 8, pad=16)
    mpi = Mpi(grid, _textured_plane(grid, 3))
    target = _camera((0.2, -0.1, 0.1), (0.0, 0.0, 10.0))
    res = render_mpi(mpi, target, np.array([0.0, 0.0, 0.0]), kernels=kernels)
    Hm = grid.homographies(target)[3]
    to_cv, from_cv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]]), np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    want = cv2.warpPerspective(mpi.planes[3], to_cv @ Hm @ from_cv, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    inside = want[..., 3] == 255
    assert inside.mean() > 0.9
    np.testing.assert_allclose(res.rgb[inside] * 255, want[inside][:, :3], atol=1.0)
    assert (res.alpha[inside] > 0.999).all()
    # the depth is plane 3's z in the target
    num, c = grid.depth_in(target)
    v, u = np.mgrid[0:H, 0:W] + 0.5
    np.testing.assert_allclose(res.depth[inside], (num[3] / (c[0] * u + c[1] * v + c[2]))[inside], rtol=1e-4)


def test_front_plane_hides_the_back_one_and_background_shows_through_empty_pixels(kernels):
    grid = PlaneGrid.around(REF, 2.0, 20.0, 4, pad=8)
    planes = np.zeros((4, grid.camera.height, grid.camera.width, 4), np.uint8)
    planes[3] = (0, 0, 255, 255)  # far plane blue, everywhere
    planes[0, :, : grid.camera.width // 2] = (255, 0, 0, 255)  # near plane red, left half
    res = render_mpi(Mpi(grid, planes), REF, np.array([0.0, 1.0, 0.0]), kernels=kernels)
    assert np.allclose(res.rgb[:, : W // 2 - 2], [1, 0, 0], atol=1e-3)
    assert np.allclose(res.rgb[:, W // 2 + 2 :], [0, 0, 1], atol=1e-3)
    assert res.depth[0, 0] == pytest.approx(2.0, rel=1e-4) and res.depth[0, -1] == pytest.approx(20.0, rel=1e-4)
    empty = render_mpi(Mpi(grid, np.zeros_like(planes)), REF, np.array([0.0, 1.0, 0.0]), kernels=kernels)
    assert np.allclose(empty.rgb, [0, 1, 0]) and (empty.alpha == 0).all() and (empty.depth == 0).all()


def _sparse_planes(grid: PlaneGrid, n: int, rng) -> np.ndarray:
    """(n, H, W, 4) uint8 premultiplied planes holding a few discs of alpha each."""
    PH, PW = grid.camera.height, grid.camera.width
    planes = np.zeros((n, PH, PW, 4), np.uint8)
    yy, xx = np.mgrid[0:PH, 0:PW]
    for i in range(n):
        for _ in range(3):
            cx, cy, r = rng.uniform(0, PW), rng.uniform(0, PH), rng.uniform(2, 12)
            a = int(rng.integers(1, 256))
            planes[i][(xx - cx) ** 2 + (yy - cy) ** 2 < r * r] = [*rng.integers(0, a + 1, 3), a]
    return planes


@settings(max_examples=10, deadline=None)
@given(st.floats(-0.4, 0.4), st.floats(-0.4, 0.4), st.floats(-0.3, 0.3), st.integers(0, 1000), st.sampled_from(KERNELS))
def test_skipping_empty_blocks_changes_no_pixel(dx, dy, dz, seed, kernels):
    """The renderer with the planes' occupancy tables draws what it draws with every block
    marked occupied (nothing skipped): sparse blobs of alpha, targets all round."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 6, pad=12)
    rng = np.random.default_rng(seed)
    planes = _sparse_planes(grid, 6, rng)
    target = _camera((dx, dy, dz), (rng.uniform(-1, 1), rng.uniform(-1, 1), 10.0))
    mpi = Mpi(grid, planes)
    occupancy = occupancy_tables(planes)
    assert occupancy[:, -1, -1].max() < occupancy.shape[1] * occupancy.shape[2] / 4  # sparse: there is something to skip
    full = np.zeros_like(occupancy)
    full[:, 1:, 1:] = np.arange(1, occupancy.shape[1])[:, None] * np.arange(1, occupancy.shape[2])[None, :]
    skipped = render_mpi(mpi, target, np.array([0.1, 0.2, 0.3]), occupancy, kernels=kernels)
    every = render_mpi(mpi, target, np.array([0.1, 0.2, 0.3]), full, kernels=kernels)
    np.testing.assert_array_equal(skipped.rgb, every.rgb)
    np.testing.assert_array_equal(skipped.alpha, every.alpha)
    np.testing.assert_array_equal(skipped.depth, every.depth)


@pytest.mark.skipif(not render_cpp.available(), reason="the C++ MPI kernel does not build on this machine")
@settings(max_examples=15, deadline=None)
@given(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(-0.4, 0.4), st.integers(0, 1000), st.integers(1, 3))
@example(0.0, 0.0, 0.0, 831, 3)  # a pixel 0.3 % covered, where the expected depth is a ratio of two tiny sums
def test_cpp_kernel_draws_what_the_numba_kernel_draws(dx, dy, dz, seed, size):
    """Sparse planes seen from targets all round, at sizes that are not multiples of a
    tile, some looking past the planes' edges: the two kernels agree to float32 rounding,
    but for a pixel that stops compositing one plane apart at the transmittance cut (it
    differs by at most T_MIN of that plane's colour and depth).

    Depth is compared as the kernels accumulate it, coverage x expected depth: the expected
    depth alone is that sum over the coverage, and where a pixel is barely covered the
    C++ kernel's float32 sample positions move its few thousandths of alpha enough to shift
    the ratio by more than a rounding error."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 7, pad=12)
    rng = np.random.default_rng(seed)
    planes = _sparse_planes(grid, 7, rng)
    planes[-1, ..., :3] = rng.integers(0, 256, (*planes.shape[1:3], 3))
    planes[-1, ..., 3] = 255  # an opaque back plane: most pixels stop before the end
    target = _camera((dx, dy, dz), (rng.uniform(-2, 2), rng.uniform(-2, 2), 10.0)).scaled(W * size // 2 + 3, H * size // 2 + 5)
    bg = np.array([0.1, 0.2, 0.3])
    # with confidence planes the two draw the same confidence-weighted blend
    confidence = rng.integers(0, 256, planes.shape[:3]).astype(np.uint8) if seed % 2 else None
    a = render_mpi(Mpi(grid, planes, confidence), target, bg, kernels="numba")
    b = render_mpi(Mpi(grid, planes, confidence), target, bg, kernels="cpp")
    np.testing.assert_allclose(b.rgb, a.rgb, atol=2e-3)
    np.testing.assert_allclose(b.alpha, a.alpha, atol=2e-3)
    np.testing.assert_allclose(b.alpha * b.depth, a.alpha * a.depth, rtol=2e-3, atol=T_MIN * grid.depths.max())
    assert np.abs(b.rgb - a.rgb).mean() < 1e-4
    assert np.abs(b.alpha * b.depth - a.alpha * a.depth).mean() < 1e-4
    if confidence is not None:  # the weights, which a single MPI's render divides out
        sums = []
        for kernel in ("numba", "cpp"):
            acc = [np.zeros((target.height, target.width, 3), np.float32)] + [np.zeros((target.height, target.width), np.float32) for _ in range(3)]
            _Planes(Mpi(grid, planes, confidence), kernel).draw(target, 0.5, *acc)
            sums.append(acc[3])
        assert sums[0].max() > 0.1 and sums[0].min() >= 0.5 * CONF_FLOOR - 1e-7
        np.testing.assert_allclose(sums[1], sums[0], atol=2e-3)


def test_a_pixels_confidence_is_composited_as_its_colour(kernels):
    """The weight an MPI draws a pixel with is CONF_FLOOR plus its planes' confidences
    averaged by their weights in the composite: the pixel's colour, were each plane
    pixel's colour its confidence. Seen from the reference camera, where every plane's
    texel falls on the pixel and no sample interpolates."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 6, pad=12)
    rng = np.random.default_rng(3)
    planes = _sparse_planes(grid, 6, rng)
    planes[-1, ..., 3] = 255
    confidence = rng.integers(0, 256, planes.shape[:3]).astype(np.uint8)
    probe = planes.copy()  # the same alphas, the confidence as the (premultiplied) red
    probe[..., 0] = np.round(confidence * (planes[..., 3] / 255.0))

    def draw(mpi):
        acc = [np.zeros((H, W, 3), np.float32)] + [np.zeros((H, W), np.float32) for _ in range(3)]
        _Planes(mpi, kernels).draw(REF, 1.0, *acc)
        return acc

    weighted, shown = draw(Mpi(grid, planes, confidence)), draw(Mpi(grid, probe))
    expected = shown[0][..., 0] / shown[1] + CONF_FLOOR
    np.testing.assert_allclose(weighted[3], expected, atol=3e-3)
    # not the confidence of one plane, such as the one where the transmittance falls below
    # one half (the surface the pixel mostly shows)
    a = planes[:, 12:-12, 12:-12, 3] / 255.0
    before = np.cumprod(np.concatenate([np.ones_like(a[:1]), 1 - a[:-1]]), 0)
    crossing = np.argmax(before * (1 - a) < 0.5, axis=0)
    mostly = np.take_along_axis(confidence[:, 12:-12, 12:-12], crossing[None], 0)[0] / 255.0 + CONF_FLOOR
    assert np.mean(np.abs(weighted[3] - mostly) > 0.05) > 0.02


def test_without_the_cpp_kernel_the_numba_one_renders(monkeypatch, tmp_path, caplog):
    monkeypatch.setattr(render_cpp, "_compiler", lambda: None)
    monkeypatch.setenv("IBR_KERNEL_CACHE", str(tmp_path))
    monkeypatch.delenv("IBR_MPI_KERNELS", raising=False)
    render_cpp.library.cache_clear()
    try:
        with caplog.at_level("WARNING"):
            assert render_kernel("auto") == "numba"
        assert "no C++ compiler" in caplog.text
        with pytest.raises(RuntimeError, match="could not be built"):
            render_kernel("cpp")
        grid = PlaneGrid.around(REF, 2.0, 20.0, 4, pad=8)
        planes = np.zeros((4, grid.camera.height, grid.camera.width, 4), np.uint8)
        planes[2] = (0, 255, 0, 255)
        assert np.allclose(MpiRenderer([Mpi(grid, planes)], radius=5.0).render(REF).rgb, [0, 1, 0], atol=1e-3)
    finally:
        render_cpp.library.cache_clear()
    with pytest.raises(ValueError, match="kernels must be one of"):
        render_kernel("fortran")


def test_fit_compositor_agrees_with_the_renderer():
    """The torch path the fit optimizes and the numba renderer draw the same image (to the
    uint8 quantization of the stored planes)."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 6, pad=12)
    rng = np.random.default_rng(1)
    rgba = rng.uniform(0, 1, (6, 4, grid.camera.height, grid.camera.width)).astype(np.float32)
    rgba[:, 3] = cv2.GaussianBlur(rgba[:, 3].transpose(1, 2, 0), (0, 0), 3).transpose(2, 0, 1) * 0.8
    model = MpiModel(grid, rgba)
    target = _camera((0.15, 0.1, -0.1), (0.2, 0.0, 10.0))
    bg = np.array([0.2, 0.4, 0.6], np.float32)
    with torch.no_grad():
        rgb_t, cover_t = model.render(target, torch.from_numpy(bg))
    res = render_mpi(Mpi.from_rgba(grid, model.rgba().detach().numpy()), target, bg)
    np.testing.assert_allclose(res.rgb, rgb_t.permute(1, 2, 0).numpy(), atol=0.02)
    np.testing.assert_allclose(res.alpha, cover_t.numpy(), atol=0.02)


def test_composite_weights_sum_to_coverage():
    rgba = torch.rand(5, 4, 7, 9)
    rgb, cover, w = composite(rgba[:, :3], rgba[:, 3], torch.zeros(3))
    torch.testing.assert_close(w.sum(0), cover)
    assert float(cover.max()) <= 1 + 1e-6


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0, 1), st.floats(0, 1))
def test_alpha_priors_value_and_gradient_are_autograds_of_the_written_out_priors(seed, lambda_tv, lambda_sparsity):
    """The hand-written gradient of alpha_priors equals autograd's through the plain
    expression: lambda_tv (mean |down differences| + mean |across differences|) +
    lambda_sparsity mean a (1 - a)."""
    a = torch.rand(4, 6, 7, generator=torch.Generator().manual_seed(seed))
    a[0, :2, :2] = 0.5  # ties: equal neighbours, where |d| has subgradient 0 on both sides
    a1, a2 = a.clone().requires_grad_(), a.clone().requires_grad_()
    plain = lambda_tv * ((a1[:, 1:] - a1[:, :-1]).abs().mean() + (a1[:, :, 1:] - a1[:, :, :-1]).abs().mean()) \
        + lambda_sparsity * (a1 * (1 - a1)).mean()
    plain.backward()
    ours = alpha_priors(a2, lambda_tv, lambda_sparsity)
    ours.backward()
    torch.testing.assert_close(ours, plain, rtol=1e-5, atol=1e-7)
    # an element is a sum of float32 terms up to the largest gradient's size, which can
    # cancel to near 0: its rounding is a few ulps of that size, not of the element
    torch.testing.assert_close(a2.grad, a1.grad, rtol=1e-5, atol=1e-5 * float(a1.grad.abs().max()))


def test_plane_sweep_init_puts_a_textured_plane_on_its_depth():
    """Photos of one textured plane at the depth of plane 5: the initial alpha puts the
    weight of most pixels there."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 10, pad=0)
    truth = Mpi(grid, _textured_plane(grid, 5, seed=3))
    views = []
    for k, eye in enumerate([(0, 0, 0), (0.3, 0, 0), (-0.3, 0.1, 0), (0, -0.3, 0.05), (0.2, 0.25, 0)]):
        cam = _camera(eye, name=f"v{k}")
        views.append((cam, render_mpi(truth, cam, np.zeros(3)).rgb))
    init = plane_sweep_init(grid, views, temperature=0.0003, window=5)
    a = init[:, 3]
    trans = np.cumprod(np.concatenate([np.ones_like(a[:1]), 1 - a[:-1]]), axis=0)
    winner = np.argmax(a * trans, axis=0)
    centre = winner[10:-10, 10:-10]
    assert (centre == 5).mean() > 0.8


def test_plane_sweep_init_extends_the_photos_edges_onto_plane_pixels_none_sees():
    """The reference photo alone on a grid padded by 8 pixels: the pad, which no photo
    sees, takes the colour of the nearest pixel the photo sees on each plane (its frame's
    edge), not a flat grey; inside the frame every plane holds the photo."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 4, pad=8)
    rng = np.random.default_rng(5)
    photo = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    colour = plane_sweep_init(grid, [(REF, photo)], temperature=0.0003, window=5)[:, :3].transpose(0, 2, 3, 1)
    for i in range(len(grid.depths)):
        np.testing.assert_allclose(colour[i, 8:-8, 8:-8], photo, atol=1e-5)
        np.testing.assert_allclose(colour[i, 0, 0], photo[0, 0], atol=1e-5)  # the corner: the photo's corner
        np.testing.assert_allclose(colour[i, 8 + 20, :8], np.repeat(photo[20, :1], 8, 0), atol=1e-5)  # left of row 20
        np.testing.assert_allclose(colour[i, -1, 8 + 30], photo[-1, 30], atol=1e-5)  # below column 30


def test_pruned_plane_pixels_stay_transparent_and_the_fit_still_fits():
    """Pruning two thirds into the fit clears the faint plane pixels for good (0 in the
    stored uint8 after the remaining steps) and keeps the opaque ones: the fitted MPI still
    reproduces its training views."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 8, pad=0)
    truth = Mpi(grid, _textured_plane(grid, 4, seed=2))
    views = []
    for k, eye in enumerate([(0, 0, 0), (0.3, 0, 0), (-0.3, 0.1, 0), (0, -0.3, 0.05)]):
        cam = _camera(eye, name=f"v{k}")
        views.append((cam, render_mpi(truth, cam, np.zeros(3)).rgb))
    init = plane_sweep_init(grid, views, temperature=0.0003, window=5)
    faint = init[:, 3] < 0.05
    assert 0.2 < faint.mean() < 0.99  # the initialisation is foggy: something to prune
    model = MpiModel(grid, init)
    fit(model, views, np.zeros(3, np.float32), FitOptions(iterations=12, prune_alpha=0.05, prune_at=0.5))
    with torch.no_grad():
        fitted = Mpi.from_rgba(grid, model.rgba().numpy())
    # every plane pixel faint at the start was still faint at the pruning, or was pruned:
    # none of them is visible now, and pruning left none between 0 and the threshold
    alpha = fitted.planes[..., 3]
    assert (alpha[faint] == 0).mean() > 0.95
    assert ((alpha > 0) & (alpha < 0.05 * 255 * 0.5)).mean() < 0.01
    for cam, img in views:
        err = np.abs(render_mpi(fitted, cam, np.zeros(3)).rgb - img).mean()
        assert err < 0.03, err


def test_colour_sweeps_reach_the_photos_colours_with_the_alphas_held():
    """An MPI with the true alphas (plane 4 opaque in front of a half-transparent plane 6)
    and grey colours: a few least-squares sweeps over the colours bring its views to the
    photos, which gradient steps do not in as many passes, and leave the alphas as they
    were; a prior towards the current colours slows them."""
    from pipeline.methods.mpi.fit import solve_colours

    grid = PlaneGrid.around(REF, 2.0, 20.0, 8, pad=0)
    planes = _textured_plane(grid, 6, seed=3)
    planes[6] = (planes[6].astype(np.float32) * 0.5).astype(np.uint8)  # half transparent, premultiplied
    front = _textured_plane(grid, 4, seed=5)
    planes[4, :, : W // 2] = front[4, :, : W // 2]  # opaque on the left half only
    truth = Mpi(grid, planes)
    bg = np.array([0.2, 0.3, 0.4], np.float32)
    views = []
    for k, eye in enumerate([(0, 0, 0), (0.3, 0, 0), (-0.3, 0.1, 0), (0, -0.3, 0.05)]):
        cam = _camera(eye, name=f"v{k}")
        views.append((cam, render_mpi(truth, cam, bg).rgb))
    rgba = np.zeros((len(grid.depths), 4, H, W), np.float32)
    rgba[:, :3] = 0.5
    rgba[:, 3] = planes[..., 3] / 255
    model = MpiModel(grid, rgba)
    alpha_before = model.alpha.detach().clone()

    def error(m):
        with torch.no_grad():
            return np.mean([np.abs(m.render(cam, torch.from_numpy(bg))[0].numpy().transpose(1, 2, 0) - img).mean() for cam, img in views])

    start = error(model)
    solve_colours(model, views, bg, sweeps=4, prior=0.0)
    assert error(model) < 0.1 * start, (error(model), start)
    assert torch.equal(model.alpha, alpha_before)
    stepped = MpiModel(grid, rgba)
    fit(stepped, views, bg, FitOptions(iterations=16, lambda_tv=0, lambda_sparsity=0))
    assert error(model) < 0.5 * error(stepped)
    # a prior worth as many views as see each pixel halves the first sweep's step
    full, pulled = MpiModel(grid, rgba), MpiModel(grid, rgba)
    solve_colours(full, views, bg, sweeps=1, prior=0.0)
    solve_colours(pulled, views, bg, sweeps=1, prior=len(views))
    assert error(full) < error(pulled) < 0.8 * start


def test_prune_clears_below_the_threshold_only():
    grid = PlaneGrid.around(REF, 2.0, 20.0, 3, pad=0)
    rgba = np.full((3, 4, grid.camera.height, grid.camera.width), 0.5, np.float32)
    rgba[0, 3] = 0.01
    rgba[1, 3, :10] = 0.2
    model = MpiModel(grid, rgba)
    n = prune(model, 0.1)
    assert n == grid.camera.height * grid.camera.width
    a = torch.sigmoid(model.alpha).detach().numpy()[:, 0]
    assert a[0].max() < 1e-9 and float(model.alpha.detach()[0].max()) == DEAD_LOGIT
    np.testing.assert_allclose(a[1, :10], 0.2, rtol=1e-4)
    np.testing.assert_allclose(a[2], 0.5, rtol=1e-4)


def _red_and_blue_mpis():
    """Two MPIs a unit apart, each an opaque back plane: red in REF, blue in "other"."""
    grid_a = PlaneGrid.around(REF, 2.0, 20.0, 4, pad=8)
    other = _camera((1.0, 0.0, 0.0), (1.0, 0.0, 10.0), name="other")
    grid_b = PlaneGrid.around(other, 2.0, 20.0, 4, pad=8)
    red = np.zeros((4, grid_a.camera.height, grid_a.camera.width, 4), np.uint8)
    red[3] = (255, 0, 0, 255)
    blue = red.copy()
    blue[3] = (0, 0, 255, 255)
    return grid_a, grid_b, red, blue


def test_mpi_renderer_blends_the_nearest_references(kernels):
    grid_a, grid_b, red, blue = _red_and_blue_mpis()
    mpis = [Mpi(grid_a, red), Mpi(grid_b, blue)]
    r = MpiRenderer(mpis, radius=5.0, blend=2, kernels=kernels)
    near_a = r.render(_camera((0.05, 0.0, 0.0), (0.05, 0.0, 10.0)))
    near_b = r.render(_camera((0.95, 0.0, 0.0), (0.95, 0.0, 10.0)))
    centre = (slice(H // 2 - 5, H // 2 + 5), slice(W // 2 - 5, W // 2 + 5))
    assert near_a.rgb[centre][..., 0].mean() > near_a.rgb[centre][..., 2].mean()
    assert near_b.rgb[centre][..., 2].mean() > near_b.rgb[centre][..., 0].mean()
    assert r.render(REF).rgb.dtype == np.float32
    # the blend is the cost-weighted mean of the two MPIs' own renders
    from pipeline.render import view_costs

    between = _camera((0.4, 0.05, 0.0), (0.4, 0.0, 10.0))
    w = 1.0 / view_costs([m.grid.camera for m in mpis], between, 5.0)
    w = w / w.sum()
    a, b = (render_mpi(m, between, r.background, kernels=kernels) for m in mpis)
    both = r.render(between)
    np.testing.assert_allclose(both.rgb, w[0] * a.rgb + w[1] * b.rgb, atol=1e-5)
    np.testing.assert_allclose(both.alpha, w[0] * a.alpha + w[1] * b.alpha, atol=1e-5)
    assert 0.1 < w[0] < 0.9


@pytest.mark.parametrize("kernels", KERNELS)
def test_blend_weighs_each_mpi_by_its_confidence_per_pixel(kernels):
    """Where one MPI's reference did not see what a pixel shows (confidence 0), the other
    MPI's colour is the pixel's, however near the first MPI's reference the target is;
    where both are sure, both show, the nearer one more."""
    grid_a, grid_b, red, blue = _red_and_blue_mpis()
    unsure_left = np.full(red.shape[:3], 255, np.uint8)
    unsure_left[..., : grid_a.camera.width // 2] = 0
    sure = np.full(red.shape[:3], 255, np.uint8)
    r = MpiRenderer([Mpi(grid_a, red, unsure_left), Mpi(grid_b, blue, sure)], radius=5.0, blend=2, kernels=kernels)
    near_a = r.render(_camera((0.05, 0.0, 0.0), (0.05, 0.0, 10.0)))
    rows = slice(H // 2 - 5, H // 2 + 5)
    left, right = near_a.rgb[rows, 5 : W // 2 - 10], near_a.rgb[rows, W // 2 + 10 : W - 5]
    assert left[..., 2].min() > 0.95 and left[..., 0].max() < 0.05  # red's reference did not see it
    assert right[..., 0].mean() > right[..., 2].mean() > 0.02  # both sure: the nearer dominates
    np.testing.assert_allclose(near_a.rgb.sum(-1), 1.0, atol=2e-3)  # a blend, not a sum
    np.testing.assert_allclose(near_a.alpha, 1.0, atol=2e-3)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 1000), st.sampled_from(KERNELS))
def test_gate_scales_each_pixels_weight_and_skips_closed_tiles(seed, kernel):
    """A gated draw adds gate times the ungated draw to every accumulator, pixel by pixel;
    where the gate is 0 nothing is added."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 5, pad=10)
    rng = np.random.default_rng(seed)
    planes = _sparse_planes(grid, 5, rng)
    planes[-1, ..., 3] = 255
    confidence = rng.integers(0, 256, planes.shape[:3]).astype(np.uint8)
    target = _camera((rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 0.0))
    gate = rng.uniform(0, 1, (H, W)).astype(np.float32)
    gate[:, : W // 3] = 0  # whole tiles closed
    gate[rng.uniform(size=(H, W)) < 0.2] = 0  # closed pixels in open tiles
    draw = _Planes(Mpi(grid, planes, confidence), kernel)
    full = [np.zeros((H, W, 3), np.float32)] + [np.zeros((H, W), np.float32) for _ in range(3)]
    gated = [np.zeros_like(a) for a in full]
    draw.draw(target, 0.7, *full)
    draw.draw(target, 0.7, *gated, gate=gate)
    assert full[3].min() > 0
    for f, g in zip(full, gated):
        expect = f * (gate[..., None] if f.ndim == 3 else gate)
        np.testing.assert_allclose(g, expect, rtol=1e-5, atol=1e-7)
    assert not gated[3][gate == 0].any()
    surest = np.full((H, W), 0.0, np.float32)
    draw.draw(target, 0.7, *[np.zeros_like(a) for a in full], surest=surest)
    np.testing.assert_allclose(surest, full[3] / 0.7, rtol=1e-5)  # the confidence drawn at each pixel


def test_unsure_gate_ramps_with_the_confidence_and_closes_sparse_blocks():
    from pipeline.methods.mpi.render import GATE_BLOCK, GATE_MIN_OPEN, UNSURE_HI, UNSURE_LO, unsure_gate

    b = GATE_BLOCK
    surest = np.ones((2 * b, 3 * b), np.float32)
    surest[:b, :b] = UNSURE_LO / 2  # an unsure block: full gate
    surest[:b, b : 2 * b] = (UNSURE_LO + UNSURE_HI) / 2  # half way: half the gate
    surest[b, 2 * b : 2 * b + GATE_MIN_OPEN - 1] = 0.0  # too few open pixels: closed
    gate = np.empty_like(surest)
    assert unsure_gate(surest, np.float32(0.5), gate) == 2 * b * b
    np.testing.assert_allclose(gate[:b, :b], 0.5)
    np.testing.assert_allclose(gate[:b, b : 2 * b], 0.25, rtol=1e-5)
    assert not gate[:, 2 * b :].any() and not gate[b:].any()


@pytest.mark.parametrize("kernels", KERNELS)
def test_the_next_mpi_joins_only_where_the_nearest_are_unsure(kernels):
    """Three MPIs: the two nearest (red, blue) unsure of the left half of the view, the
    third (green) sure everywhere. From between them, on the left the green MPI's colour
    shows; on the right, where the two nearest are sure, the render is their blend alone.
    From red's reference the render is the two's blend everywhere."""
    grid_a, grid_b, red, blue = _red_and_blue_mpis()
    far = _camera((0.5, 1.2, 0.0), (0.5, 1.2, 10.0), name="far")
    grid_c = PlaneGrid.around(far, 2.0, 20.0, 4, pad=8)
    green = np.zeros((4, grid_c.camera.height, grid_c.camera.width, 4), np.uint8)
    green[3] = (0, 255, 0, 255)
    unsure_left = np.full(red.shape[:3], 255, np.uint8)
    unsure_left[..., : grid_a.camera.width // 2] = 0
    mpis = [Mpi(grid_a, red, unsure_left), Mpi(grid_b, blue, unsure_left.copy()),
            Mpi(grid_c, green, np.full(green.shape[:3], 255, np.uint8))]
    target = _camera((0.5, 0.0, 0.0), (0.5, 0.0, 10.0))
    with_next = MpiRenderer(mpis, radius=5.0, blend=2, kernels=kernels).render(target)
    two = MpiRenderer(mpis, radius=5.0, blend=2, kernels=kernels, backup=False).render(target)
    rows = slice(H // 2 - 5, H // 2 + 5)
    left, right = (slice(5, W // 2 - 12), slice(W // 2 + 12, W - 5))
    assert with_next.rgb[rows, left][..., 1].min() > 0.95  # green: the only MPI sure there
    assert two.rgb[rows, left][..., 1].max() < 0.05
    np.testing.assert_allclose(with_next.rgb[rows, right], two.rgb[rows, right], atol=1e-6)
    # at a reference, its MPI all but reproduces the view: the next one stays out
    at_red = _camera((0.01, 0.0, 0.0), (0.01, 0.0, 10.0))
    np.testing.assert_allclose(MpiRenderer(mpis, radius=5.0, blend=2, kernels=kernels).render(at_red).rgb,
                               MpiRenderer(mpis, radius=5.0, blend=2, kernels=kernels, backup=False).render(at_red).rgb, atol=1e-6)


def test_reference_confidence_falls_behind_the_first_surface_and_outside_the_frame():
    from pipeline.methods.mpi.planes import OUTSIDE_CONFIDENCE, reference_confidence

    alpha = np.zeros((5, 10, 12), np.float32)
    alpha[2] = 1.0  # an opaque plane
    alpha[1, :, :6] = 0.5  # half opaque in front of it on the left
    conf = reference_confidence(alpha, pad=2)
    inside = (slice(2, 8), slice(2, 10))
    np.testing.assert_allclose(conf[:2][(slice(None), *inside)], 1.0)  # in front of the surfaces
    np.testing.assert_allclose(conf[2][inside][:, :4], 0.5)  # seen through the half-opaque one
    np.testing.assert_allclose(conf[2][inside][:, 4:], 1.0)
    np.testing.assert_allclose(conf[3:][(slice(None), *inside)], 0.0)  # behind the opaque plane
    np.testing.assert_allclose(conf[0, 0], OUTSIDE_CONFIDENCE)  # the pad
    np.testing.assert_allclose(conf[0, :, :2], OUTSIDE_CONFIDENCE)


def test_references_spread_and_direction_spread():
    cams = [_camera((x, 0.0, 0.0), (x, 0.0, 10.0), name=f"c{i}") for i, x in enumerate(np.linspace(-1, 1, 9))]
    refs = spread_cameras(cams, 3)
    assert refs[0] == 4 and sorted(refs[1:]) == [0, 8]
    assert direction_spread_deg(cams) < 1e-6
    turned = cams + [_camera((0.0, 0.0, 0.0), (10.0, 0.0, 0.0), name="side")]
    assert direction_spread_deg(turned) > 60


def test_seed_surface_shares_the_surface_between_the_planes_either_side_with_the_photo_colour():
    """A depth map at half the reference's size (the depth stage's own resolution) of a
    surface a quarter of the way from plane 6 to plane 7 in inverse depth on the left
    half, none on the right: on the left, the planes in front turn transparent, planes 6
    and 7 take the photo's colour with front-to-back weights 0.75 and 0.25 of `alpha`;
    the planes behind, the right half and the pad keep the sweep."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 10, pad=6)
    rng = np.random.default_rng(2)
    sweep = rng.uniform(0.2, 0.8, (10, 4, grid.camera.height, grid.camera.width)).astype(np.float32)
    photo = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
    half = REF.scaled(W // 2, H // 2)
    inv = 1.0 / grid.depths
    depth = np.zeros((H // 2, W // 2), np.float32)
    depth[:, : W // 4] = 1.0 / (0.75 * inv[6] + 0.25 * inv[7])
    rgba = sweep.copy()
    on_grid = depth_on_grid(grid, half, depth)
    assert on_grid.shape == (grid.camera.height, grid.camera.width) and not on_grid[:6].any()
    known = seed_surface(rgba, grid, on_grid, *photo_on_grid(grid, REF, photo), alpha=0.9)
    left = (slice(6, 6 + H), slice(6, 6 + W // 2 - 2))  # inside the frame, clear of the edge
    assert known[left].all() and not known[6:6 + H, 6 + W // 2 + 2:6 + W].any() and not known[:, :6].any()
    assert (rgba[:6, 3][(slice(None),) + left] == 0).all()
    a6, a7 = rgba[6, 3][left], rgba[7, 3][left]
    np.testing.assert_allclose(a6, 0.9 * 0.75, atol=1e-4)
    np.testing.assert_allclose((1 - a6) * a7, 0.9 * 0.25, atol=1e-4)
    for i in (6, 7):
        np.testing.assert_allclose(rgba[i, :3].transpose(1, 2, 0)[left], photo[:, : W // 2 - 2], atol=1e-5)
    np.testing.assert_array_equal(rgba[8:][(slice(None), slice(None)) + left], sweep[8:][(slice(None), slice(None)) + left])
    right = (slice(6, 6 + H), slice(6 + W // 2 + 2, 6 + W))
    np.testing.assert_array_equal(rgba[(slice(None), slice(None)) + right], sweep[(slice(None), slice(None)) + right])


@settings(max_examples=50, deadline=None)
@given(st.floats(0.0, 1.0), st.floats(0.05, 0.99))
@example(0.0, 0.9).via("a surface on the nearest plane")
@example(1.0, 0.9).via("a surface on the farthest plane")
def test_a_seeded_surface_weighs_its_planes_to_its_own_inverse_depth(t, alpha):
    """For a surface anywhere from the nearest plane to the farthest (t in [0, 1] of the
    inverse-depth range), the front-to-back weights of the seeded planes sum to `alpha`
    and their mean inverse depth is the surface's: the planes show it at its own parallax
    (to first order) in views beside the reference. Surfaces beyond either bound take the
    bound's plane."""
    grid = PlaneGrid.around(REF, 2.0, 20.0, 8, pad=0)
    inv = 1.0 / grid.depths
    s = np.array([inv[0] + t * (inv[-1] - inv[0]), inv[0] * 1.5, inv[-1] * 0.5])
    shape = (1, 3)
    rgba = np.zeros((8, 4) + shape, np.float32)
    rgba[:, 3] = 1.0  # the sweep's planes, told apart from the seeded ones (alpha < 1)
    depth = (1.0 / s).reshape(shape).astype(np.float32)
    seed_surface(rgba, grid, depth, np.ones(shape, bool), np.zeros(shape + (3,), np.float32), alpha)
    a = rgba[:, 3, 0].astype(np.float64)  # (8, 3)
    trans = np.cumprod(np.vstack([np.ones((1, 3)), 1 - a[:-1]]), axis=0)
    w = a * trans
    # the seeded surface's planes: the weights in front of the first sweep plane left
    surface_planes = w * (np.cumsum(a == 1.0, axis=0) == 0)
    np.testing.assert_allclose(surface_planes.sum(0), alpha, atol=1e-5)
    mean_inv = (surface_planes * inv[:, None]).sum(0) / surface_planes.sum(0)
    np.testing.assert_allclose(mean_inv[0], 1.0 / depth[0, 0], rtol=1e-5)
    np.testing.assert_allclose(mean_inv[1:], [inv[0], inv[-1]], rtol=1e-6)


def test_snap_moves_a_depth_jump_onto_the_photos_edge_and_leaves_the_rest():
    """A foreground square whose depth map reaches 3 px past its outline in the photo on
    one side and stops 2 px short of it on another: near the jumps the depth takes the
    side whose colour the pixel has, so the jumps land on the outline; pixels away from
    the jumps, unknown ones and those the photo does not see keep their depth."""
    from pipeline.methods.mpi.edges import depth_jumps, snap_to_photo_edges

    rng = np.random.default_rng(4)
    h, w = 60, 80
    photo = np.zeros((h, w, 3), np.float32)
    photo[...] = 0.2 + 0.02 * rng.uniform(size=(h, w, 1))  # a dark, slightly noisy background
    photo[20:40, 30:50] = (0.9, 0.3, 0.1)  # the square
    depth = np.full((h, w), 8.0, np.float32)
    depth += 0.02 * np.arange(w, dtype=np.float32)[None]  # a slanted background, no jump
    depth[20:40, 27:48] = 2.0  # past the left outline by 3, short of the right one by 2
    depth[5:8, 5:8] = 0  # a hole: no depth, not a jump
    seen = np.ones((h, w), bool)
    seen[:, 75:] = False
    snapped = snap_to_photo_edges(depth, photo, seen, radius=7)
    np.testing.assert_allclose(snapped[22:38, 30:50], 2.0, rtol=1e-5)  # the square's rows, inside its outline
    background = 8.0 + 0.02 * np.arange(24, 30)
    # the overhang on the left back on the background (a median of its slant, biased a
    # little towards the side the window holds more of)
    np.testing.assert_allclose(snapped[22:38, 24:30], np.broadcast_to(background, (16, 6)), rtol=0.02)
    assert (snapped[22:38, 48:50] < 2.1).all()  # the gap on the right filled by the square
    far = np.ones((h, w), bool)
    far[10:50, 15:62] = False
    np.testing.assert_array_equal(snapped[far], depth[far])  # away from the jumps: untouched
    assert not depth_jumps(depth)[3:10, 3:10].any()  # the hole's border is no jump
    np.testing.assert_array_equal(snapped[5:8, 5:8], 0)
    np.testing.assert_array_equal(snap_to_photo_edges(depth, photo, seen, radius=0), depth)


def _square_left_of_ref(z: float = 5.0):
    """An Open3D RaycastingScene of a square at depth z in front of REF's left half (REF
    looks down +z from the origin: x = 0 splits its image), reaching far beyond its frame."""
    from pipeline.geometry.raycast import raycasting_scene

    verts = np.array([[-100.0, -100.0, z], [0.0, -100.0, z], [0.0, 100.0, z], [-100.0, 100.0, z]])
    return raycasting_scene(verts, np.array([[0, 1, 2], [0, 2, 3]]))


def test_mesh_surface_takes_the_mesh_where_it_covers_and_the_fallback_elsewhere():
    """The square at z = 5 before the left half: there the square's depth; on the right
    the fallback's (7, with a hole of 0)."""
    fallback = np.full((H, W), 7.0, np.float32)
    fallback[:10, -10:] = 0
    z = mesh_surface(_square_left_of_ref(), REF, fallback)
    assert z.shape == (H, W) and z.dtype == np.float32
    np.testing.assert_allclose(z[:, : W // 2 - 1], 5.0, rtol=1e-5)
    np.testing.assert_array_equal(z[10:, W // 2 + 1:], 7.0)
    assert (z[:10, -10:] == 0).all()


def test_reference_surfaces_on_the_grid_take_the_mesh_into_the_pad_and_the_depth_map_where_it_misses():
    """The reference's depth map (half size, 7 everywhere) and the square at 5 before its
    left half: on the grid the square's depth on the left, pad included; the depth map on
    the right inside the frame; nothing in the right pad. Without the mesh, the depth
    map alone, nothing in the pad."""
    from pipeline.stages.depth import DepthMaps

    grid = PlaneGrid.around(REF, 2.0, 20.0, 10, pad=6)
    half = REF.scaled(W // 2, H // 2)
    maps = DepthMaps(None, {"ref": half}, {"ref": np.full((H // 2, W // 2), 7.0, np.float32)}, None)
    both = ReferenceSurfaces(maps, _square_left_of_ref()).on_grid(grid)
    mid = 6 + W // 2  # the grid column of the reference's x = 0
    np.testing.assert_allclose(both[:, : mid - 1], 5.0, rtol=1e-5)
    np.testing.assert_array_equal(both[6:6 + H, mid + 1:6 + W], 7.0)
    assert not both[:, 6 + W:].any()
    alone = ReferenceSurfaces(maps).on_grid(grid)
    np.testing.assert_array_equal(alone[6:6 + H, 6:6 + W], 7.0)
    assert not alone[:6].any() and not alone[:, :6].any()
    assert ReferenceSurfaces(DepthMaps(None, {}, {}, None)).on_grid(grid) is None


def test_the_mpi_stage_plans_the_depth_and_mesh_stages_only_where_they_seed_it():
    from pipeline.core.dag import params_lookup, resolve_order
    from pipeline.core.registry import methods, stages

    every = stages()

    def order(config):
        return resolve_order(every, ["proxy"], methods()["mpi"], params_lookup(every, config))

    assert order({}) == ["ingest", "sfm", "split", "depth", "mesh", "mpi"]
    assert order({"mpi": {"surface": "depth"}}) == ["ingest", "sfm", "split", "depth", "mpi"]
    assert order({"mpi": {"surface_alpha": 0.0}}) == ["ingest", "sfm", "split", "mpi"]


@pytest.mark.slow
def test_mpi_stage_warns_on_a_capture_that_is_not_forward_facing(small_depth_run):
    """The sample capture's arc turns about 90 degrees: the stage warns and names the
    methods made for it; its planes are exported as PNGs with their depths. Seeded from
    the depth maps alone (mpi.surface=depth), the run computes no mesh."""
    import json

    from conftest import SMALL_DEPTH
    from pipeline.core.config import build_config
    from pipeline.core.run import run_pipeline
    from test_methods import SMALL

    photos, wd = small_depth_run
    cfg = build_config(None, SMALL_DEPTH + SMALL["mpi"] + ("mpi.surface=depth",), {("run", "method"): "mpi"})
    _, arts = run_pipeline(photos, wd, cfg, until="mpi", show_progress=False)
    assert "mesh" not in arts and set(arts["mpi"].meta["inputs"]) == {"sfm", "split", "ingest", "depth"}
    assert json.loads(arts["mpi"].file("mpi.json").read_text())["mpis"][0]["seeded_share"] > 0
    warnings = " ".join(arts["mpi"].meta["warnings"])
    assert "not forward-facing" in warnings and "--method gs" in warnings
    folder = arts["mpi"].path / "planes" / "mpi_0"
    doc = json.loads((folder / "planes.json").read_text())
    pngs = sorted(folder.glob("plane_*.png"))
    assert len(pngs) == len(doc["depths"]) == 16
    img = cv2.imread(str(pngs[-1]), cv2.IMREAD_UNCHANGED)
    assert img.shape[2] == 4 and img[..., 3].max() > 200  # the far plane closes the stack


def test_plane_residuals_mark_where_the_fitted_mpi_misses_its_photos():
    """An MPI whose opaque plane 3 reproduces its views but for a square that the photos
    show brighter: on plane 3 the residual is high where the square's rays meet it and
    about 0 elsewhere; trust falls there, and is 0 where no view looks (made up)."""
    from pipeline.methods.mpi.fit import plane_residuals
    from pipeline.methods.mpi.planes import residual_trust

    grid = PlaneGrid.around(REF, 2.0, 20.0, 6, pad=8)
    truth = Mpi(grid, _textured_plane(grid, 3, seed=4))
    bg = np.zeros(3, np.float32)
    # every alpha is 0 or 1, so the premultiplied planes are the straight RGBA the model takes
    model = MpiModel(grid, truth.planes.transpose(0, 3, 1, 2).astype(np.float32) / 255)
    views = []
    for k, eye in enumerate([(0, 0, 0), (0.2, 0, 0), (0, 0.2, 0)]):
        cam = _camera(eye, name=f"v{k}")
        photo = render_mpi(truth, cam, bg).rgb.copy()
        photo[30:42, 40:56] = np.clip(photo[30:42, 40:56] + 0.3, 0, 1)  # what the MPI does not hold
        views.append((cam, photo))
    res = plane_residuals(model, views, bg)
    assert res.shape == (6, grid.camera.height, grid.camera.width)
    # the reference view's square on plane 3: its pixels, offset by the pad
    square = res[3, 8 + 32:8 + 40, 8 + 42:8 + 54]
    assert np.nanmin(square) > 0.1
    rest = res[3, 8 + 4:8 + 24, 8 + 4:8 + 30]  # far from where any view's square lands
    assert np.nanmax(rest) < 0.02
    trust = residual_trust(res, 0.02)
    assert trust[3, 8 + 36, 8 + 48] < 0.01 and trust[3, 8 + 10, 8 + 10] > 0.5
    assert np.isnan(res[3, 0, 0]) and trust[3, 0, 0] == 0.0  # the pad's corner: no view sees it
    assert (residual_trust(res, 0.0) == 1).all()


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6))
def test_over_kernel_and_its_gradient_equal_the_torch_compositor(seed, D):
    """The numba over-compositing (the fit's) draws what fit.composite draws and has its
    autograd gradient, opaque planes (alpha 1) included."""
    from pipeline.methods.mpi.over import over

    gen = torch.Generator().manual_seed(seed)
    colour = torch.rand(D, 3, 5, 11, generator=gen)
    alpha = torch.rand(D, 5, 11, generator=gen)
    alpha[0, 0, :3] = 1.0
    bg = torch.rand(3, generator=gen)
    weights = torch.rand(3, 5, 11, generator=gen)
    c1, a1 = colour.clone().requires_grad_(), alpha.clone().requires_grad_()
    c2, a2 = colour.clone().requires_grad_(), alpha.clone().requires_grad_()
    ref = composite(c1, a1, bg)[0]
    (ref * weights).sum().backward()
    ours = over(c2, a2, bg)
    (ours * weights).sum().backward()
    torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(c2.grad, c1.grad, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a2.grad, a1.grad, rtol=1e-4, atol=1e-5)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 4))
def test_warp_kernel_and_its_gradient_equal_grid_sample(seed, D):
    """The numba warp (the fit's) samples what grid_sample samples (bilinear, zeros outside,
    align_corners=False) and has its gradient in colour and alpha, for coordinates inside,
    across the border, far outside and behind the target (-2)."""
    from pipeline.methods.mpi.fit import _warp
    from pipeline.methods.mpi.warp import warp

    gen = torch.Generator().manual_seed(seed)
    colour = torch.rand(D, 3, 6, 9, generator=gen)
    alpha = torch.rand(D, 6, 9, generator=gen)
    grid = torch.rand(D, 5, 7, 2, generator=gen) * 2.6 - 1.3  # a band beyond every edge
    grid[:, 0, :2] = -2.0
    wc, wa = torch.rand(D, 3, 5, 7, generator=gen), torch.rand(D, 5, 7, generator=gen)
    c1, a1 = colour.clone().requires_grad_(), alpha.clone().requires_grad_()
    c2, a2 = colour.clone().requires_grad_(), alpha.clone().requires_grad_()
    rc, ra = _warp(c1, grid), _warp(a1[:, None], grid)[:, 0]
    ((rc * wc).sum() + (ra * wa).sum()).backward()
    oc, oa = warp(c2, a2, grid)
    ((oc * wc).sum() + (oa * wa).sum()).backward()
    torch.testing.assert_close(oc, rc, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(oa, ra, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(c2.grad, c1.grad, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(a2.grad, a1.grad, rtol=1e-5, atol=1e-6)


def test_warp_kernel_gradient_of_one_output_alone():
    """Where the loss uses only the warped colour, the alpha planes' gradient is zero."""
    from pipeline.methods.mpi.warp import warp

    colour = torch.rand(2, 3, 4, 4, requires_grad=True)
    alpha = torch.rand(2, 4, 4, requires_grad=True)
    grid = torch.zeros(2, 3, 3, 2)
    oc, _ = warp(colour, alpha, grid)
    oc.sum().backward()
    assert colour.grad.abs().sum() > 0
    assert alpha.grad is None or float(alpha.grad.abs().sum()) == 0.0
