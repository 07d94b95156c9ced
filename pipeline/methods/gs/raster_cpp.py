"""The rasterizer's C++ kernels (pipeline/methods/gs/kernels/), built on first use.

composite.cpp: the compositing forward and backward, vectorized over pixels; same inputs
and outputs as the numba kernels of pipeline.methods.gs.raster_cpu, which remain the fallback
where no C++ compiler works. projection.cpp: the EWA projection with a hand-written
backward (pipeline.methods.gs.projection is its torch definition and reference).

One shared library (pipeline.native builds and caches it), composite.cpp compiled with
``-ffast-math`` for glibc's vector exp.
"""

from __future__ import annotations

import ctypes
import logging
from functools import lru_cache
from pathlib import Path

import numpy as np

from ... import native

log = logging.getLogger(__name__)

KERNELS_DIR = Path(__file__).with_name("kernels")
# source file -> its extra flags
SOURCES = {"composite.cpp": ["-ffast-math"], "projection.cpp": []}


def _compiler() -> str | None:
    return native.compiler()


def build() -> Path:
    """Path of the compiled library, compiling it if needed. Raises RuntimeError (with the
    compiler's message) where it cannot be built."""
    lib = native.Library("raster_kernels", KERNELS_DIR, SOURCES, libs=("-lmvec", "-lm"))
    return native.build(lib, _compiler())


_F = {np.dtype(np.float32): "f32", np.dtype(np.float64): "f64"}


@lru_cache(maxsize=1)
def library() -> ctypes.CDLL | None:
    """The loaded kernels, or None (with one warning) where they cannot be built."""
    try:
        lib = ctypes.CDLL(str(build()))
    except (RuntimeError, OSError) as exc:
        log.warning("C++ rasterizer kernels unavailable, using the slower numba kernels: %s", exc)
        return None
    p, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    f64 = ctypes.c_double
    for suffix in _F.values():
        getattr(lib, f"ibr_forward_{suffix}").argtypes = [p] * 10 + [i64] * 4 + [i32] + [p] * 4
        getattr(lib, f"ibr_backward_{suffix}").argtypes = [p] * 9 + [i64] * 5 + [p] * 4 + [i32, p]
        getattr(lib, f"ibr_project_forward_{suffix}").argtypes = [p, p, i64, i64, f64, i64] + [p] * 4 + [i32] + [p] * 4
        getattr(lib, f"ibr_project_backward_{suffix}").argtypes = [p, p, i64, i64, f64, i64] + [p] * 6 + [i32] + [p] * 3
    return lib


def available() -> bool:
    return library() is not None


threads = native.threads


def _ptr(a: np.ndarray, dtype) -> int:
    if a.dtype != dtype or not a.flags.c_contiguous:
        raise TypeError(f"expected a C-contiguous {np.dtype(dtype)} array, got {a.dtype}")
    return a.ctypes.data


def tile_order(offsets: np.ndarray) -> np.ndarray:
    """(n_tiles,) int64 order in which these kernels hand out the tiles of `offsets`: by
    decreasing list length, costliest first, so no thread is left with a long tile at the
    end."""
    return np.argsort(-np.diff(offsets), kind="stable").astype(np.int64)


def forward(means2d, conics, colors, opacities, depths, extents, background, offsets, ids, order, width, height, tiles_x):
    """As pipeline.methods.gs.raster_cpu.forward: image (H, W, 3), t_final (H, W), last (H, W)
    int64, depth_sum (H, W)."""
    dt = means2d.dtype
    fn = getattr(library(), f"ibr_forward_{_F[dt]}")
    image = np.empty((height, width, 3), dt)
    t_final = np.empty((height, width), dt)
    last = np.empty((height, width), np.int64)
    depth_sum = np.empty((height, width), dt)
    fn(
        *(_ptr(a, dt) for a in (means2d, conics, colors, opacities, depths)),
        _ptr(extents, np.int64), _ptr(background, dt), _ptr(offsets, np.int64), _ptr(ids, np.int32), _ptr(order, np.int64),
        order.shape[0], width, height, tiles_x, threads(),
        _ptr(image, dt), _ptr(t_final, dt), _ptr(last, np.int64), _ptr(depth_sum, dt),
    )
    return image, t_final, last, depth_sum


def backward(means2d, conics, colors, opacities, extents, background, offsets, ids, order, width, height, tiles_x, t_final, last, v_image, v_alpha):
    """As pipeline.methods.gs.raster_cpu.backward: v_means2d (N, 2), v_conics (N, 3), v_colors
    (N, 3), v_opacities (N,)."""
    dt = means2d.dtype
    fn = getattr(library(), f"ibr_backward_{_F[dt]}")
    n = means2d.shape[0]
    nt = threads()
    grads = np.zeros((nt, n, 9), np.float64)
    fn(
        *(_ptr(a, dt) for a in (means2d, conics, colors, opacities)),
        _ptr(extents, np.int64), _ptr(background, dt), _ptr(offsets, np.int64), _ptr(ids, np.int32), _ptr(order, np.int64),
        order.shape[0], width, height, tiles_x, n,
        _ptr(t_final, dt), _ptr(last, np.int64), _ptr(v_image, dt), _ptr(v_alpha, dt), nt, grads.ctypes.data,
    )
    g = grads.sum(axis=0).astype(dt)
    return g[:, 0:2].copy(), g[:, 2:5].copy(), g[:, 5:8].copy(), g[:, 8].copy()


def project_forward(means, quats, scales, opacities, viewmat, K, width, height, near):
    """EWA projection (numpy, one float type): means (N, 3), quats (N, 4), scales (N, 3),
    opacities (N,) or None, viewmat (4, 4), K (3, 3). Returns means2d (N, 2), conics (N, 3),
    depths (N,), extents (N, 2) int64 — as pipeline.methods.gs.projection.project_gaussians."""
    dt = means.dtype
    n = means.shape[0]
    fn = getattr(library(), f"ibr_project_forward_{_F[dt]}")
    means2d, conics, depths = np.empty((n, 2), dt), np.empty((n, 3), dt), np.empty(n, dt)
    extents = np.empty((n, 2), np.int64)
    fn(
        _ptr(viewmat, dt), _ptr(K, dt), width, height, near, n,
        _ptr(means, dt), _ptr(quats, dt), _ptr(scales, dt), None if opacities is None else _ptr(opacities, dt), threads(),
        _ptr(means2d, dt), _ptr(conics, dt), _ptr(depths, dt), _ptr(extents, np.int64),
    )
    return means2d, conics, depths, extents


def project_backward(means, quats, scales, viewmat, K, width, height, near, v_means2d, v_conics, v_depths):
    """Gradients of the projection: v_means (N, 3), v_quats (N, 4), v_scales (N, 3) from
    v_means2d (N, 2), v_conics (N, 3) and v_depths (N,) or None."""
    dt = means.dtype
    n = means.shape[0]
    fn = getattr(library(), f"ibr_project_backward_{_F[dt]}")
    v_means, v_quats, v_scales = np.empty((n, 3), dt), np.empty((n, 4), dt), np.empty((n, 3), dt)
    fn(
        _ptr(viewmat, dt), _ptr(K, dt), width, height, near, n,
        _ptr(means, dt), _ptr(quats, dt), _ptr(scales, dt), _ptr(v_means2d, dt), _ptr(v_conics, dt),
        None if v_depths is None else _ptr(v_depths, dt), threads(),
        _ptr(v_means, dt), _ptr(v_quats, dt), _ptr(v_scales, dt),
    )
    return v_means, v_quats, v_scales
