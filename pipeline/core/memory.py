"""Keeping freed memory in the process.

glibc's malloc serves blocks above a threshold (at most 32 MB) with mmap and returns them
to the system on free, so a loop that allocates the same large tensors every step (the
MPI fit's warped planes, about 90 MB each; Gaussian training) pays a page fault per 4 KiB
page every step: on the MPI fit a third of the time went to the kernel. Raising the mmap
and trim thresholds keeps such blocks in the heap to be reused.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

_done = False


def keep_freed_memory(mmap_threshold: int = 1 << 30, trim_threshold: int = (1 << 31) - 1) -> bool:
    """Serve blocks below `mmap_threshold` bytes from the heap and keep up to
    `trim_threshold` bytes of freed heap; idempotent. False where the C library is not
    glibc (nothing changes there). Older glibc refuse thresholds above 32 MB; then 32 MB."""
    global _done
    if _done:
        return True
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    if not mallopt(M_MMAP_THRESHOLD, mmap_threshold) and not mallopt(M_MMAP_THRESHOLD, 32 << 20):
        return False
    _done = bool(mallopt(M_TRIM_THRESHOLD, trim_threshold))
    return _done
