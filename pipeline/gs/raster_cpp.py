"""The vectorized C++ rasterizer kernels (raster_kernels.cpp), built on first use.

Same inputs and outputs as the numba kernels of pipeline.gs.raster_cpu, which remain the
fallback where no C++ compiler works. The shared library is compiled with
``g++ -O3 -march=native -ffast-math`` (linked without it) (vector exp from glibc's libmvec) into
``$IBR_KERNEL_CACHE`` (default ``~/.cache/ibr/kernels``), named by a hash of the
source, the compiler command and the CPU's feature flags, so an edit, a new compiler or
another CPU builds anew; it is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import shutil
import subprocess
import tempfile
from functools import lru_cache
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("raster_kernels.cpp")
COMPILE_FLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp-simd", "-fPIC", "-std=c++17"]
# Linked in a second step without -ffast-math: with it, GCC links crtfastmath.o into the
# library, whose load would switch the whole process to flush-denormals-to-zero.
LINK_FLAGS = ["-shared", "-pthread"]
LIBS = ["-lmvec", "-lm"]


def cache_dir() -> Path:
    env = os.environ.get("IBR_KERNEL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ibr" / "kernels"


def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return ""


def _compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")


def build() -> Path:
    """Path of the compiled library, compiling it if needed. Raises RuntimeError (with the
    compiler's message) where it cannot be built."""
    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler (g++) found")
    source = SOURCE.read_bytes()
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    digest = hashlib.sha256(b"\0".join([source, " ".join(COMPILE_FLAGS + LINK_FLAGS + LIBS).encode(), version.encode(), _cpu_flags().encode()])).hexdigest()[:16]
    lib = cache_dir() / f"raster_kernels-{digest}.so"
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        obj, so = Path(tmp) / "raster_kernels.o", Path(tmp) / "raster_kernels.so"
        for cmd in ([cxx, *COMPILE_FLAGS, "-c", str(SOURCE), "-o", str(obj)], [cxx, *LINK_FLAGS, str(obj), "-o", str(so), *LIBS]):
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
        os.replace(so, lib)
    return lib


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
    for suffix in _F.values():
        getattr(lib, f"ibr_forward_{suffix}").argtypes = [p] * 10 + [i64] * 4 + [i32] + [p] * 4
        getattr(lib, f"ibr_backward_{suffix}").argtypes = [p] * 9 + [i64] * 5 + [p] * 4 + [i32, p]
    return lib


def available() -> bool:
    return library() is not None


def threads() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def _ptr(a: np.ndarray, dtype) -> int:
    if a.dtype != dtype or not a.flags.c_contiguous:
        raise TypeError(f"expected a C-contiguous {np.dtype(dtype)} array, got {a.dtype}")
    return a.ctypes.data


def cost_order(offsets: np.ndarray) -> np.ndarray:
    """(n_tiles,) int64 tiles by decreasing list length: handed out costliest first, so
    no thread is left with a long tile at the end."""
    return np.argsort(-np.diff(offsets), kind="stable").astype(np.int64)


def forward(means2d, conics, colors, opacities, depths, extents, background, offsets, ids, order, width, height, tiles_x):
    """As pipeline.gs.raster_cpu.forward: image (H, W, 3), t_final (H, W), last (H, W)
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
    """As pipeline.gs.raster_cpu.backward: v_means2d (N, 2), v_conics (N, 3), v_colors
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
