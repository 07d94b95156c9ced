"""keep_freed_memory: a large block freed and allocated again is reused, not faulted in
from the system again (each case in a fresh interpreter: malloc settings are per process)."""

import subprocess
import sys

import pytest

from pipeline.core.memory import keep_freed_memory

LOOP = """
import ctypes, resource, sys
from pipeline.core.memory import keep_freed_memory
if sys.argv[1] == "keep":
    assert keep_freed_memory()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
n = 64 << 20  # above glibc's largest dynamic mmap threshold (32 MB)
def once():
    p = libc.malloc(n)
    ctypes.memset(p, 1, n)
    libc.free(p)
once()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(5):
    once()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    res = subprocess.run([sys.executable, "-c", LOOP, mode], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    return int(res.stdout.split()[-1])


def test_a_large_block_freed_and_allocated_again_is_reused():
    if not keep_freed_memory():
        pytest.skip("the C library is not glibc: mallopt is not available")
    pages = (64 << 20) // 4096
    assert _faults("default") >= 4 * pages, "glibc's default maps a 64 MB block afresh each time"
    assert _faults("keep") < pages / 10
