"""The Gaussian rasterizer: projection geometry, SH, and the CPU kernels' forward and
backward against the dense pure-torch reference (float64, exact gradients by autograd).
The kernel tests run on both implementations, the vectorized C++ one and the numba
fallback (the `kernels` fixture)."""

import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.methods.gs import raster_cpp
from pipeline.methods.gs.projection import DILATION, covariances, project_gaussians, quat_to_rotmat
from pipeline.methods.gs.rasterize import TileBins, composite_cpu, rasterization
from pipeline.methods.gs.reference import composite_reference
from pipeline.methods.gs.sh import eval_sh, num_sh_bases, rgb_to_sh

F64 = torch.float64


AVAILABLE_KERNELS = ("cpp", "numba") if raster_cpp._compiler() else ("numba",)


@pytest.fixture(params=["cpp", "numba"])
def kernels(request, monkeypatch):
    """Select the CPU kernels for everything the test renders (IBR_RASTER_KERNELS)."""
    if request.param == "cpp" and raster_cpp._compiler() is None:
        pytest.skip("no C++ compiler on this machine: only the numba kernels can run")
    monkeypatch.setenv("IBR_RASTER_KERNELS", request.param)
    return request.param


def scene(seed: int, n: int, opacity=(0.05, 0.95), dtype=F64):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * 0.4 + torch.tensor([0.0, 0.0, 3.0], dtype=dtype)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.1 + 0.02
    lo, hi = opacity
    opac = torch.rand(n, generator=g, dtype=dtype) * (hi - lo) + lo
    coeffs = torch.randn(n, 16, 3, generator=g, dtype=dtype) * 0.3
    return means, quats, scales, opac, coeffs


def view(width=40, height=30, dtype=F64):
    K = torch.tensor([[40.0, 0, width / 2], [0, 40.0, height / 2], [0, 0, 1]], dtype=dtype)
    return torch.eye(4, dtype=dtype), K, width, height


def render_both(means, quats, scales, opac, colors, bg, viewmat, K, W, H, kernels="auto"):
    out = {}
    for name in ("cpu", "reference"):
        m2, con, d, ext = project_gaussians(means, quats, scales, viewmat, K, W, H, 0.01, opac)
        if name == "cpu":
            out[name] = composite_cpu(m2, con, colors, opac, bg, TileBins(m2, ext, d, W, H, kernels))
        else:
            out[name] = composite_reference(m2, con, colors, opac, bg, ext, d, W, H)
    return out


@pytest.mark.parametrize("seed,opacity", [(0, (0.05, 0.95)), (1, (0.9, 1.0)), (2, (0.002, 0.05))])
def test_cpu_backward_matches_autograd_through_the_reference(seed, opacity, kernels):
    means, quats, scales, opac, coeffs = scene(seed, 60, opacity)
    colors = torch.rand(60, 3, dtype=F64)
    leaves = [t.requires_grad_() for t in (means, quats, scales, opac, colors)]
    bg = torch.tensor([0.2, 0.3, 0.4], dtype=F64)
    viewmat, K, W, H = view()
    wi = torch.randn(H, W, 3, dtype=F64, generator=torch.Generator().manual_seed(9))
    wa = torch.randn(H, W, dtype=F64, generator=torch.Generator().manual_seed(10))
    out = render_both(means, quats, scales, opac, colors, bg, viewmat, K, W, H)
    grads = {}
    for name, (img, alpha) in out.items():
        grads[name] = torch.autograd.grad((img * wi).sum() + (alpha * wa).sum(), leaves)
    torch.testing.assert_close(out["cpu"][0], out["reference"][0], rtol=0, atol=1e-12)
    torch.testing.assert_close(out["cpu"][1], out["reference"][1], rtol=0, atol=1e-12)
    for a, b, what in zip(grads["cpu"], grads["reference"], ("means", "quats", "scales", "opacities", "colors")):
        assert b.abs().max() > 0, f"{what}: no gradient in this scene"
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12 * float(b.abs().max()), msg=what)


def test_opaque_scene_stops_at_the_transmittance_floor(kernels):
    means, quats, scales, opac, _ = scene(1, 60, (0.995, 1.0))
    viewmat, K, W, H = view()
    out = render_both(means, quats, scales, opac, torch.rand(60, 3, dtype=F64), torch.zeros(3, dtype=F64), viewmat, K, W, H)
    t_final = 1 - out["cpu"][1]
    assert t_final.min() < 1e-3, "the scene should be opaque somewhere"
    assert t_final.min() >= 1e-4 * (1 - 1e-9), "compositing stops before T falls below 1e-4"
    torch.testing.assert_close(out["cpu"][1], out["reference"][1], rtol=0, atol=1e-12)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 40))
def test_float32_forward_matches_the_reference(seed, n):
    for kernels in AVAILABLE_KERNELS:
        _float32_forward_matches_the_reference(seed, n, kernels)


def _float32_forward_matches_the_reference(seed, n, kernels):
    means, quats, scales, opac, _ = scene(seed, n)
    colors = torch.rand(n, 3, dtype=F64, generator=torch.Generator().manual_seed(seed))
    viewmat, K, W, H = view(37, 29)  # partial tiles at the right and bottom edges
    ref = render_both(means, quats, scales, opac, colors, torch.ones(3, dtype=F64), viewmat, K, W, H)["reference"]
    f = [t.float() for t in (means, quats, scales, opac, colors)]
    out = render_both(*f, torch.ones(3), viewmat.float(), K.float(), W, H, kernels)["cpu"]
    assert torch.allclose(out[0].double(), ref[0], atol=2e-4)


def test_full_rasterization_with_sh_degree_3_matches_reference_gradients(kernels):
    means, quats, scales, opac, coeffs = scene(5, 30)
    leaves = [t.requires_grad_() for t in (means, quats, scales, opac, coeffs)]
    viewmat, K, W, H = view()
    img, alpha, _ = rasterization(means, quats, scales, opac, coeffs, viewmat, K, W, H, sh_degree=3, backend="cpu")
    g_cpu = torch.autograd.grad(img.square().sum(), leaves)
    m2, con, d, ext = project_gaussians(means, quats, scales, viewmat, K, W, H, 0.01, opac)
    dirs = means.detach() - 0
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    rgb = (eval_sh(3, coeffs, dirs) + 0.5).clamp_min(0)
    ref, _ = composite_reference(m2, con, rgb, opac, torch.zeros(3, dtype=F64), ext, d, W, H)
    g_ref = torch.autograd.grad(ref.square().sum(), leaves)
    torch.testing.assert_close(img, ref, rtol=0, atol=1e-12)
    for a, b in zip(g_cpu, g_ref):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12 * float(b.abs().max()))


# -- projection ---------------------------------------------------------------------


@settings(max_examples=30, deadline=None)
@given(q=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: sum(v * v for v in q) > 1e-3))
def test_quaternion_rotation_is_orthonormal(q):
    R = quat_to_rotmat(torch.tensor([q], dtype=F64))[0]
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=F64), atol=1e-12, rtol=0)
    assert torch.linalg.det(R) == pytest.approx(1.0, abs=1e-12)


def test_identity_quaternion_and_scales_give_diagonal_covariance():
    cov = covariances(torch.tensor([[1.0, 0, 0, 0]], dtype=F64), torch.tensor([[0.1, 0.2, 0.3]], dtype=F64))[0]
    torch.testing.assert_close(cov, torch.diag(torch.tensor([0.01, 0.04, 0.09], dtype=F64)))


def test_projected_mean_and_covariance_agree_with_the_camera_and_sampling():
    """The 2D mean is Camera.project of the 3D mean; the EWA covariance matches the
    covariance of projected samples of a small Gaussian (plus the 0.3 px^2 dilation)."""
    K = intrinsics(300.0, 310.0, 161.0, 119.0)
    eye = np.array([0.3, -0.2, -2.0])
    R = look_at(eye, np.zeros(3), np.array([0.0, -1.0, 0.0]))
    cam = Camera(K, R, -R @ eye, 320, 240)
    mean = np.array([[0.1, 0.05, 0.2]])
    q = torch.tensor([[0.9, 0.2, -0.3, 0.1]], dtype=F64)
    s = torch.tensor([[0.01, 0.004, 0.007]], dtype=F64)
    m2, con, depth, ext = project_gaussians(
        torch.tensor(mean), q, s, torch.tensor(cam.world_to_camera), torch.tensor(K), cam.width, cam.height
    )
    uv, z = cam.project(mean)
    np.testing.assert_allclose(m2.numpy(), uv, atol=1e-9)
    assert float(depth[0]) == pytest.approx(float(z[0]))
    rng = np.random.default_rng(0)
    cov3 = covariances(q, s)[0].numpy()
    pts = rng.multivariate_normal(mean[0], cov3, size=200_000)
    uv_s, _ = cam.project(pts)
    cov2 = np.cov(uv_s.T) + DILATION * np.eye(2)
    a, b, c = con[0].numpy()
    np.testing.assert_allclose(np.linalg.inv([[a, b], [b, c]]), cov2, rtol=0.02)
    assert abs(int(ext[0, 0]) - 3 * np.sqrt(cov2[0, 0])) < 1.5 and abs(int(ext[0, 1]) - 3 * np.sqrt(cov2[1, 1])) < 1.5


def test_gaussians_behind_the_camera_or_off_screen_are_culled():
    means = torch.tensor([[0.0, 0, -1.0], [0.0, 0, 2.0], [50.0, 0, 2.0]], dtype=F64)
    quats = torch.tensor([[1.0, 0, 0, 0]] * 3, dtype=F64)
    scales = torch.full((3, 3), 0.01, dtype=F64)
    viewmat, K, W, H = view()
    _, _, _, ext = project_gaussians(means, quats, scales, viewmat, K, W, H)
    assert ext[0].tolist() == [0, 0] and ext[1, 0] > 0 and ext[2].tolist() == [0, 0]


@pytest.mark.parametrize("seed", [0, 1])
def test_cpp_projection_matches_the_torch_definition_and_its_gradients(seed):
    """The C++ projection against project_gaussians (float64, autograd): a rotated,
    translated camera; Gaussians behind it, near the edge (the Jacobian clamp), off
    screen, faint (opacity-limited boxes) and with unnormalized quaternions."""
    if raster_cpp._compiler() is None:
        pytest.skip("no C++ compiler on this machine")
    from pipeline.methods.gs.rasterize import project

    g = torch.Generator().manual_seed(seed)
    n = 300
    means = torch.randn(n, 3, generator=g, dtype=F64) * torch.tensor([2.0, 1.5, 1.5], dtype=F64) + torch.tensor([0, 0, 2.5], dtype=F64)
    quats = torch.randn(n, 4, generator=g, dtype=F64) * 3
    scales = torch.rand(n, 3, generator=g, dtype=F64) * 0.2 + 0.005
    opac = torch.rand(n, generator=g, dtype=F64)
    R = quat_to_rotmat(torch.tensor([[0.97, 0.1, -0.2, 0.05]], dtype=F64))[0]
    viewmat = torch.eye(4, dtype=F64)
    viewmat[:3, :3], viewmat[:3, 3] = R, torch.tensor([0.1, -0.2, 0.3], dtype=F64)
    K = torch.tensor([[50.0, 0, 31.0], [0, 52.0, 23.5], [0, 0, 1]], dtype=F64)
    W, H = 64, 48
    leaves = [t.clone().requires_grad_() for t in (means, quats, scales)]
    ref = project_gaussians(*leaves, viewmat, K, W, H, 0.01, opac)
    leaves2 = [t.clone().requires_grad_() for t in (means, quats, scales)]
    out = project(*leaves2, viewmat, K, W, H, 0.01, opac, kernels="cpp")
    assert (ref[3][:, 0] == 0).any() and (ref[3][:, 0] > 0).any(), "the scene should cull some and keep some"
    for a, b in zip(out[:3], ref[:3]):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert torch.equal(out[3], ref[3])
    w = [torch.randn(t.shape, generator=g, dtype=F64) for t in ref[:3]]
    g_ref = torch.autograd.grad(sum((r * wi).sum() for r, wi in zip(ref[:3], w)), leaves)
    g_out = torch.autograd.grad(sum((o * wi).sum() for o, wi in zip(out[:3], w)), leaves2)
    for a, b, what in zip(g_out, g_ref, ("means", "quats", "scales")):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12 * float(b.abs().max()), msg=what)


# -- spherical harmonics -----------------------------------------------------------


def test_sh_dc_roundtrip_and_higher_bands_vanish_when_zero():
    rgb = torch.rand(10, 3, dtype=F64)
    coeffs = torch.zeros(10, num_sh_bases(3), 3, dtype=F64)
    coeffs[:, 0] = rgb_to_sh(rgb)
    dirs = torch.nn.functional.normalize(torch.randn(10, 3, dtype=F64), dim=-1)
    for degree in range(4):
        torch.testing.assert_close(eval_sh(degree, coeffs, dirs) + 0.5, rgb)


def test_sh_band_one_is_linear_in_the_direction():
    coeffs = torch.zeros(1, 4, 3, dtype=F64)
    coeffs[0, 3, 0] = 1.0  # the x band: -C1 * x
    d = torch.tensor([[1.0, 0, 0]], dtype=F64)
    assert float(eval_sh(1, coeffs, d)[0, 0]) == pytest.approx(-0.4886025119029199)
    assert float(eval_sh(1, coeffs, -d)[0, 0]) == pytest.approx(0.4886025119029199)


def test_sh_basis_is_orthonormal_on_the_sphere():
    """The 16 real SH basis functions satisfy integral Y_i Y_j dOmega = delta_ij (Monte
    Carlo over uniform directions), which pins every constant and sign pattern up to a
    sign per function."""
    from pipeline.methods.gs.sh import sh_basis

    d = torch.randn(400_000, 3, dtype=F64, generator=torch.Generator().manual_seed(0))
    d = d / d.norm(dim=-1, keepdim=True)
    Y = sh_basis(3, d)
    gram = 4 * np.pi * (Y.T @ Y) / len(d)
    torch.testing.assert_close(gram, torch.eye(16, dtype=F64), rtol=0, atol=0.02)


def test_eval_sh_gradient_matches_finite_differences():
    coeffs = torch.randn(5, 16, 3, dtype=F64, generator=torch.Generator().manual_seed(1)).requires_grad_()
    dirs = torch.randn(5, 3, dtype=F64, generator=torch.Generator().manual_seed(2))
    dirs = (dirs / dirs.norm(dim=-1, keepdim=True)).requires_grad_()
    assert torch.autograd.gradcheck(lambda c, d: eval_sh(3, c, d), (coeffs, dirs))


def test_ssim_backward_matches_autograd():
    from pipeline.render.losses import ssim, ssim_autograd

    g = torch.Generator().manual_seed(3)
    ref = torch.rand(23, 31, 3, dtype=F64, generator=g)
    img = (ref + 0.2 * torch.randn(23, 31, 3, dtype=F64, generator=g)).clamp(0, 1).requires_grad_()
    a = ssim(img, ref)
    b = ssim_autograd(img, ref)
    assert float(a.detach()) == pytest.approx(float(b.detach()), abs=1e-12)
    ga = torch.autograd.grad(a, img)[0]
    gb = torch.autograd.grad(b, img)[0]
    torch.testing.assert_close(ga, gb, rtol=1e-9, atol=1e-12)
    assert float(ssim(ref, ref)) == pytest.approx(1.0, abs=1e-9)


def test_cpu_and_gsplat_backends_agree():
    from pipeline.methods.gs.rasterize import gsplat_available

    if not gsplat_available():
        pytest.skip("gsplat backend needs CUDA and the gsplat package; this machine has neither")
    means, quats, scales, opac, coeffs = scene(7, 200, dtype=torch.float32)
    viewmat, K, W, H = view(64, 48, dtype=torch.float32)
    cpu, a_cpu, _ = rasterization(means, quats, scales, opac, coeffs, viewmat, K, W, H, sh_degree=3, backend="cpu")
    dev = torch.device("cuda")
    gpu, a_gpu, _ = rasterization(
        *(t.to(dev) for t in (means, quats, scales, opac, coeffs, viewmat, K)), W, H, sh_degree=3, backend="gsplat"
    )
    # gsplat bins by a square of 3 sigma of the largest eigenvalue, we by the per-axis box;
    # pixels differ only where alpha < 1/255 was cut differently.
    assert (cpu - gpu.cpu()).abs().max() < 0.02
    assert (cpu - gpu.cpu()).abs().mean() < 1e-3


def test_rendered_depth_is_the_expected_z_of_an_opaque_gaussian(kernels):
    from pipeline.methods.gs.render import GaussianRenderer

    g = {
        "means": torch.tensor([[0.0, 0.0, 3.0]]),
        "log_scales": torch.log(torch.tensor([[0.5, 0.5, 0.01]])),
        "quats": torch.tensor([[1.0, 0, 0, 0]]),
        "opacity_logits": torch.tensor([6.0]),
        "sh0": torch.zeros(1, 1, 3),
        "shN": torch.zeros(1, 0, 3),
    }
    proxy = GaussianRenderer(g, 0, near=0.01, backend="cpu")
    cam = Camera(intrinsics(40.0, 40.0, 20.0, 15.0), np.eye(3), np.zeros(3), 40, 30)
    res = proxy.render(cam)
    assert res.alpha[15, 20] > 0.9
    assert res.depth[15, 20] == pytest.approx(3.0, rel=1e-4)
    assert res.depth[0, 0] == 0.0 or res.alpha[0, 0] > 0.5


# -- the C++ kernels' build ------------------------------------------------------------


def test_loading_the_cpp_kernels_keeps_denormals():
    """-ffast-math at link time would add crtfastmath.o, whose load switches the whole
    process to flush-to-zero: torch, numpy and the tests would all compute differently."""
    if raster_cpp._compiler() is None:
        pytest.skip("no C++ compiler on this machine")
    assert raster_cpp.available()
    tiny = np.float32(1e-40)  # a float32 subnormal
    assert tiny * np.float32(1.0) > 0
    assert float(torch.tensor(1e-40, dtype=torch.float32) * 1.0) > 0


def test_without_a_compiler_the_numba_kernels_are_used(monkeypatch, tmp_path, caplog):
    from pipeline.methods.gs import raster_cpu
    from pipeline.methods.gs.rasterize import cpu_kernels

    monkeypatch.setattr(raster_cpp, "_compiler", lambda: None)
    monkeypatch.setenv("IBR_KERNEL_CACHE", str(tmp_path))
    monkeypatch.delenv("IBR_RASTER_KERNELS", raising=False)
    raster_cpp.library.cache_clear()
    try:
        with caplog.at_level("WARNING"):
            assert cpu_kernels("auto") is raster_cpu
        assert "no C++ compiler" in caplog.text
        with pytest.raises(RuntimeError, match="could not be built"):
            cpu_kernels("cpp")
    finally:
        raster_cpp.library.cache_clear()
    with pytest.raises(ValueError, match="kernels must be one of"):
        cpu_kernels("fortran")


def test_kernel_build_is_cached_by_source_and_rebuilt_after_an_edit(monkeypatch, tmp_path):
    if raster_cpp._compiler() is None:
        pytest.skip("no C++ compiler on this machine")
    monkeypatch.setenv("IBR_KERNEL_CACHE", str(tmp_path / "k"))
    first = raster_cpp.build()
    assert first.exists() and first.parent == tmp_path / "k"
    assert raster_cpp.build() == first  # cached: no second compile
    import shutil

    edited = tmp_path / "kernels"
    shutil.copytree(raster_cpp.KERNELS_DIR, edited)
    (edited / "composite.cpp").write_text((edited / "composite.cpp").read_text() + "\n// edited\n")
    monkeypatch.setattr(raster_cpp, "KERNELS_DIR", edited)
    second = raster_cpp.build()
    assert second != first and second.exists()
    assert [p.name for p in second.parent.iterdir() if not p.name.endswith(".so")] == []  # no leftovers


def test_kernels_build_in_the_temporary_directory_when_the_cache_is_not_writable(monkeypatch, tmp_path):
    if raster_cpp._compiler() is None:
        pytest.skip("no C++ compiler on this machine")
    cache = tmp_path / "readonly" / "kernels"
    monkeypatch.setenv("IBR_KERNEL_CACHE", str(cache))
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == cache else real_access(p, mode))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    lib = raster_cpp.build()
    assert lib.exists() and lib.is_relative_to(tmp_path / "tmp")
    assert not any(cache.glob("*.so"))
