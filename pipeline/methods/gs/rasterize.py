"""Gaussian splatting rasterization: one function over plain tensors, gsplat's style.

``rasterization(means, quats, scales, opacities, colors, viewmat, K, width, height)``
projects (pipeline.methods.gs.projection; by the C++ kernels with a hand-written backward where
they are built), evaluates spherical harmonics, bins
the 2D Gaussians into 16x16 tiles, sorts them by depth and alpha-composites front to
back with hand-written forward and backward CPU kernels: the vectorized C++ ones of
pipeline.methods.gs.raster_cpp (built on first use), or the numba ones of pipeline.methods.gs.raster_cpu
where no C++ compiler works.
With ``backend="gsplat"`` (the default where CUDA and gsplat are present) the whole call
goes to ``gsplat.rasterization`` instead, with the same conventions.
"""

from __future__ import annotations

import time
from functools import lru_cache

import numpy as np
import torch

from ... import native
from . import raster_cpp, raster_cpu
from .config import BACKENDS
from .projection import project_gaussians
from .sh import eval_sh

# Seconds spent in each phase of the CPU backend since the process started (for the
# training report and the benchmarks); a caller may reset it.
PHASE_SECONDS = {"projection": 0.0, "binning": 0.0, "forward": 0.0, "backward": 0.0}


@lru_cache(maxsize=1)
def gsplat_available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:  # noqa: BLE001 - any import failure means "not usable"
        return False
    return True


def resolve_backend(backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        return "gsplat" if gsplat_available() else "cpu"
    if backend == "gsplat" and not gsplat_available():
        raise RuntimeError("backend 'gsplat' needs CUDA and the gsplat package")
    return backend


KERNELS = native.KERNELS


def cpu_kernels(name: str = "auto"):
    """The module with the CPU backend's forward/backward kernels: ``cpp`` (vectorized,
    pipeline.methods.gs.raster_cpp, built on first use), ``numba`` (pipeline.methods.gs.raster_cpu, the
    fallback where no C++ compiler works) or ``auto`` (``$IBR_RASTER_KERNELS``, else cpp
    where it builds)."""
    chosen = native.choose_kernel(name, "IBR_RASTER_KERNELS", raster_cpp.available, "the C++ rasterizer kernels")
    return raster_cpp if chosen == "cpp" else raster_cpu


def _np(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy())


def _grad_np(grad: torch.Tensor | None, shape: tuple, dtype) -> np.ndarray:
    """An incoming gradient as a contiguous array of the kernels' float type (zeros where
    autograd passes None for an unused output)."""
    if grad is None:
        return np.zeros(shape, dtype)
    return np.ascontiguousarray(grad.detach().numpy().astype(dtype, copy=False))


class TileBins:
    """Tile lists of one projected view (depth-sorted Gaussian ids per 16x16 tile)."""

    def __init__(self, means2d: torch.Tensor, extents: torch.Tensor, depths: torch.Tensor, width: int, height: int, kernels: str = "auto"):
        self.kernels = cpu_kernels(kernels)
        self.width, self.height = width, height
        self.extents = _np(extents)
        self.depths = _np(depths)  # (N,) camera z, for the rendered depth
        self.tiles_x = (width + raster_cpu.TILE - 1) // raster_cpu.TILE
        self.tiles_y = (height + raster_cpu.TILE - 1) // raster_cpu.TILE
        visible = (extents[:, 0] > 0).nonzero().squeeze(1)
        order = visible[torch.argsort(depths.detach()[visible], stable=True)]
        self.offsets, self.ids = raster_cpu.bin_tiles(_np(means2d), self.extents, _np(order), self.tiles_x, self.tiles_y)
        self.order = self.kernels.tile_order(self.offsets)

    @property
    def intersections(self) -> int:
        return int(self.ids.shape[0])


class _CompositeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, background, bins: TileBins):
        t0 = time.perf_counter()
        g = [_np(means2d), _np(conics), _np(colors), _np(opacities)]
        rest = [bins.extents, _np(background)]
        image, t_final, last, depth_sum = bins.kernels.forward(
            *g, bins.depths, *rest, bins.offsets, bins.ids, bins.order, bins.width, bins.height, bins.tiles_x
        )
        PHASE_SECONDS["forward"] += time.perf_counter() - t0
        ctx.arrays, ctx.bins, ctx.t_final, ctx.last = g + rest, bins, t_final, last
        depth_sum = torch.from_numpy(depth_sum)
        ctx.mark_non_differentiable(depth_sum)  # alpha-weighted depth, for renders only
        return torch.from_numpy(image), torch.from_numpy(1.0 - t_final), depth_sum

    @staticmethod
    def backward(ctx, v_image, v_alpha, _v_depth):
        t0 = time.perf_counter()
        bins = ctx.bins
        dt = ctx.arrays[0].dtype
        v_img = _grad_np(v_image, (bins.height, bins.width, 3), dt)
        v_a = _grad_np(v_alpha, (bins.height, bins.width), dt)
        g_means, g_conics, g_colors, g_opac = bins.kernels.backward(
            *ctx.arrays, bins.offsets, bins.ids, bins.order, bins.width, bins.height, bins.tiles_x, ctx.t_final, ctx.last, v_img, v_a
        )
        PHASE_SECONDS["backward"] += time.perf_counter() - t0
        return torch.from_numpy(g_means), torch.from_numpy(g_conics), torch.from_numpy(g_colors), torch.from_numpy(g_opac), None, None


class _ProjectionCPP(torch.autograd.Function):
    """project_gaussians by the C++ kernels, with their hand-written backward."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, K, width, height, near):
        dt = means.dtype
        arrays = [_np(means), _np(quats), _np(scales)]
        cam = [_np(viewmat.to(dt)), _np(K.to(dt)), width, height, near]
        op = None if opacities is None else _np(opacities.to(dt))
        means2d, conics, depths, extents = raster_cpp.project_forward(*arrays, op, *cam)
        ctx.arrays, ctx.cam = arrays, cam
        ext = torch.from_numpy(extents)
        ctx.mark_non_differentiable(ext)
        return torch.from_numpy(means2d), torch.from_numpy(conics), torch.from_numpy(depths), ext

    @staticmethod
    def backward(ctx, v_means2d, v_conics, v_depths, _v_extents):
        dt = ctx.arrays[0].dtype
        n = ctx.arrays[0].shape[0]
        v_d = None if v_depths is None else _grad_np(v_depths, (n,), dt)
        v_means, v_quats, v_scales = raster_cpp.project_backward(
            *ctx.arrays, *ctx.cam, _grad_np(v_means2d, (n, 2), dt), _grad_np(v_conics, (n, 3), dt), v_d
        )
        return torch.from_numpy(v_means), torch.from_numpy(v_quats), torch.from_numpy(v_scales), None, None, None, None, None, None


def project(means, quats, scales, viewmat, K, width, height, near=0.01, opacities=None, kernels: str = "auto"):
    """pipeline.methods.gs.projection.project_gaussians, by the C++ kernels where those are the CPU
    kernels in use (same outputs; hand-written backward), else by the torch definition."""
    if cpu_kernels(kernels) is raster_cpp and means.device.type == "cpu":
        return _ProjectionCPP.apply(means, quats, scales, opacities, viewmat, K, width, height, float(near))
    return project_gaussians(means, quats, scales, viewmat, K, width, height, near, opacities)


def composite_cpu(means2d, conics, colors, opacities, background, bins: TileBins):
    """Front-to-back compositing of projected Gaussians (differentiable).

    means2d (N, 2), conics (N, 3), colors (N, 3), opacities (N,), background (3,).
    Returns image (H, W, 3) and alpha (H, W) = 1 - final transmittance.
    """
    image, alpha, _ = _CompositeCPU.apply(means2d, conics, colors, opacities, background, bins)
    return image, alpha


def rasterization(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    sh_degree: int | None = None,
    background: torch.Tensor | None = None,
    near: float = 0.01,
    backend: str = "auto",
):
    """Render one camera.

    means (N, 3), quats (N, 4) (w, x, y, z; any norm), scales (N, 3) scene units,
    opacities (N,) in [0, 1], colors (N, 3) RGB or, with `sh_degree`, (N, K, 3) SH
    coefficients (degree <= 3), viewmat (4, 4) world-to-camera (OpenCV axes), K (3, 3) px,
    background (3,) RGB (default black).
    Returns image (H, W, 3), alpha (H, W) and info: means2d (N, 2) (retain_grad() on it
    gives the screen-space gradient used by densification), extents (N, 2) px (0 = not
    drawn), depths (N,), and for the CPU backend the tile bins and depth_sum (H, W), the
    alpha-weighted z (divide by alpha for the expected depth).
    """
    backend = resolve_backend(backend)
    if background is None:
        background = torch.zeros(3, dtype=means.dtype, device=means.device)
    if backend == "gsplat":
        return _rasterization_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height, sh_degree, background, near)
    t0 = time.perf_counter()
    means2d, conics, depths, extents = project(means, quats, scales, viewmat, K, width, height, near, opacities)
    if sh_degree is not None:
        center = -viewmat[:3, :3].T @ viewmat[:3, 3]
        dirs = means.detach() - center
        dirs = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        rgb = (eval_sh(sh_degree, colors, dirs) + 0.5).clamp_min(0.0)
    else:
        rgb = colors
    t1 = time.perf_counter()
    bins = TileBins(means2d, extents, depths, width, height)
    PHASE_SECONDS["projection"] += t1 - t0
    PHASE_SECONDS["binning"] += time.perf_counter() - t1
    image, alpha, depth_sum = _CompositeCPU.apply(means2d, conics, rgb, opacities, background, bins)
    return image, alpha, {"means2d": means2d, "extents": extents, "depths": depths, "bins": bins, "depth_sum": depth_sum.numpy()}


def _rasterization_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height, sh_degree, background, near):
    import gsplat

    colors_out, alphas, meta = gsplat.rasterization(
        means, quats, scales, opacities, colors, viewmat[None], K[None], width, height,
        near_plane=near, sh_degree=sh_degree, backgrounds=background[None], packed=False,
        rasterize_mode="classic", eps2d=0.3,
    )
    radii = meta["radii"][0]
    extents = radii if radii.dim() == 2 else radii[:, None].expand(-1, 2)
    return colors_out[0], alphas[0, ..., 0], {"means2d": meta["means2d"], "extents": extents, "depths": meta["depths"][0], "meta": meta}
