"""The MPI renderer's C++ kernel (pipeline/methods/mpi/kernels/render.cpp, AVX2), built on
first use by pipeline.native; the numba kernel of pipeline.methods.mpi.render remains the
fallback where it does not build (no C++ compiler, a CPU without AVX2)."""

from __future__ import annotations

import ctypes
import logging
from functools import lru_cache
from pathlib import Path

import numpy as np

from ... import native

log = logging.getLogger(__name__)

KERNELS_DIR = Path(__file__).with_name("kernels")
MAX_PLANES = 256  # as kernels/render.cpp


def _compiler() -> str | None:
    return native.compiler()


def build() -> Path:
    """Path of the compiled library, compiling it if needed. Raises RuntimeError (with the
    compiler's message) where it cannot be built."""
    return native.build(native.Library("mpi_kernels", KERNELS_DIR, {"render.cpp": ["-ffast-math"]}), _compiler())


@lru_cache(maxsize=1)
def library() -> ctypes.CDLL | None:
    """The loaded kernel, or None (with one warning) where it cannot be built."""
    try:
        lib = ctypes.CDLL(str(build()))
    except (RuntimeError, OSError) as exc:
        log.warning("C++ MPI kernel unavailable, using the slower numba kernel: %s", exc)
        return None
    p, i64 = ctypes.c_void_p, ctypes.c_int64
    lib.ibr_mpi_render.argtypes = [p] * 7 + [i64] * 8 + [ctypes.c_double, ctypes.c_int] + [p] * 5
    lib.ibr_mpi_render.restype = ctypes.c_int
    return lib


def available() -> bool:
    return library() is not None


def packed_texels(planes: np.ndarray) -> np.ndarray:
    """(D, PH, PW, 4) uint8 RGBA -> (D, PH + 2, PW + 2) uint32 texels (R in the low byte)
    with a border of one transparent black texel, which the kernel samples beyond the
    plane's edge instead of testing each texel's address."""
    D, PH, PW, _ = planes.shape
    out = np.zeros((D, PH + 2, PW + 2), np.dtype("<u4"))
    out[:, 1:-1, 1:-1] = np.ascontiguousarray(planes, np.uint8).view(np.dtype("<u4"))[..., 0]
    return out


def packed_confidence(confidence: np.ndarray) -> np.ndarray:
    """(D, PH, PW) uint8 -> (D, PH + 2, PW + 2) bordered as packed_texels, flat with 4
    bytes of slack: the kernel reads each texel's byte with its right neighbour's in one
    32-bit load."""
    D, PH, PW = confidence.shape
    out = np.zeros(D * (PH + 2) * (PW + 2) + 4, np.uint8)
    out[:-4].reshape(D, PH + 2, PW + 2)[:, 1:-1, 1:-1] = confidence
    return out


def _arg(a: np.ndarray, dtype) -> int:
    if a.dtype != dtype or not a.flags.c_contiguous:
        raise TypeError(f"expected a C-contiguous {np.dtype(dtype)} array, got {a.dtype}")
    return a.ctypes.data


def render_planes(texels, occupancy, block, homographies, num, den_coeffs, confidence, gate, weight, rgb, cover, depth, wsum,
                  surest=None) -> None:
    """As pipeline.methods.mpi.render.render_planes, from packed_texels(planes), the
    planes' occupancy tables over `block` x `block` pixel blocks,
    packed_confidence(confidence) or None, and the gate and surest (H, W) float32 or None."""
    D, PH, PW = texels.shape[0], texels.shape[1] - 2, texels.shape[2] - 2
    H, W = cover.shape
    hom = np.ascontiguousarray(homographies, np.float64)
    num = np.ascontiguousarray(num, np.float64)
    den = np.ascontiguousarray(den_coeffs, np.float64)
    if D > MAX_PLANES:
        raise ValueError(f"the C++ MPI kernel draws at most {MAX_PLANES} planes, not {D}")
    if confidence is not None and confidence.size >= 2**31:
        raise ValueError("the C++ MPI kernel reads confidence planes of under 2 GB (32-bit offsets)")
    library().ibr_mpi_render(
        _arg(texels, np.uint32), _arg(occupancy, np.int32), hom.ctypes.data, num.ctypes.data, den.ctypes.data,
        None if confidence is None else _arg(confidence, np.uint8), None if gate is None else _arg(gate, np.float32),
        D, PH, PW, occupancy.shape[1] - 1, occupancy.shape[2] - 1, block, H, W, float(weight), native.threads(),
        _arg(rgb, np.float32), _arg(cover, np.float32), _arg(depth, np.float32), _arg(wsum, np.float32),
        None if surest is None else _arg(surest, np.float32),
    )
