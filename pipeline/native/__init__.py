"""C++ kernels compiled on first use: the build and the cache every kernel library shares.

A `Library` names its sources (with their own compiler flags) and headers; `build`
compiles them with ``g++ -O3 -march=native`` into one shared library in
``$IBR_KERNEL_CACHE`` (default ``~/.cache/ibr/kernels``), named by a hash of the sources,
the headers, the compiler commands, the compiler's version and the CPU's feature flags,
so an edit, a new compiler or another CPU builds anew. The library is written under a
temporary name and renamed into place, so concurrent runs never load half a file.
Headers shared by all kernels (``parallel.h``) live beside this module and are on the
include path.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

NATIVE_DIR = Path(__file__).parent
SHARED_HEADERS = ("parallel.h",)
COMPILE_FLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-fPIC", "-std=c++17")
# Linked in a separate step without -ffast-math: with it, GCC links crtfastmath.o into the
# library, whose load would switch the whole process to flush-denormals-to-zero.
LINK_FLAGS = ("-shared", "-pthread")


@dataclass(frozen=True)
class Library:
    """name: the library's file name stem. directory: where its sources and headers are.
    sources: source file -> its extra compiler flags. headers: its own headers (the shared
    ones are always included in the hash). libs: libraries to link."""

    name: str
    directory: Path
    sources: dict[str, list[str]]
    headers: tuple[str, ...] = ()
    libs: tuple[str, ...] = field(default=("-lm",))


def cache_dir() -> Path:
    env = os.environ.get("IBR_KERNEL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ibr" / "kernels"


def build_dir() -> Path:
    """cache_dir(), created; the temporary directory where it cannot be written (a
    read-only home)."""
    d = cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        if os.access(d, os.W_OK):
            return d
    except OSError:
        pass
    d = Path(tempfile.gettempdir()) / f"ibr-kernels-{os.getuid()}"
    d.mkdir(parents=True, exist_ok=True)
    return d


def cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line
    except OSError:
        pass
    return ""


def compiler() -> str | None:
    return os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")


def build(lib: Library, cxx: str | None) -> Path:
    """Path of the compiled library, compiling it if needed with the compiler `cxx`.
    Raises RuntimeError (with the compiler's message) where it cannot be built."""
    if cxx is None:
        raise RuntimeError("no C++ compiler (g++) found")
    files = [lib.directory / n for n in [*lib.sources, *lib.headers]] + [NATIVE_DIR / n for n in SHARED_HEADERS]
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True).stdout
    flags = repr((COMPILE_FLAGS, lib.sources, LINK_FLAGS, lib.libs)).encode()
    digest = hashlib.sha256(b"\0".join([*(f.read_bytes() for f in files), flags, version.encode(), cpu_flags().encode()])).hexdigest()[:16]
    name = f"{lib.name}-{digest}.so"
    for path in (cache_dir() / name, build_dir() / name):  # a read-only cache may hold it already
        if path.exists():
            return path
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        objs = [Path(tmp) / (Path(src).stem + ".o") for src in lib.sources]
        so = Path(tmp) / f"{lib.name}.so"
        include = ["-I", str(NATIVE_DIR)]
        cmds = [
            [cxx, *COMPILE_FLAGS, *extra, *include, "-c", str(lib.directory / src), "-o", str(obj)]
            for (src, extra), obj in zip(lib.sources.items(), objs)
        ]
        cmds.append([cxx, *LINK_FLAGS, *map(str, objs), "-o", str(so), *lib.libs])
        for cmd in cmds:
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} failed:\n{res.stderr[-2000:]}")
        os.replace(so, path)
    return path


KERNELS = ("auto", "cpp", "numba")


def choose_kernel(name: str, env_var: str, cpp_available: Callable[[], bool], what: str) -> str:
    """`cpp` or `numba` for a kernel choice `name` (KERNELS): `auto` is `$env_var` where set,
    else the C++ kernel where it builds. Raises ValueError for an unknown name and
    RuntimeError where `cpp` is asked for and `what` (the C++ kernels) could not be built."""
    if name == "auto":
        name = os.environ.get(env_var, "auto")
    if name not in KERNELS:
        raise ValueError(f"kernels must be one of {', '.join(KERNELS)}, got {name!r}")
    if name == "numba" or (name == "auto" and not cpp_available()):
        return "numba"
    if not cpp_available():
        raise RuntimeError(f"{what} could not be built (see the warning above)")
    return "cpp"


def threads() -> int:
    """Threads a kernel may use: the CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1
