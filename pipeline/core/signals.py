"""SIGTERM handled like Ctrl-C: the stage that runs is interrupted, nothing of it is
published, the workdir lock is released, and the CLI says so and exits 143 (130 for
Ctrl-C). pycolmap's logging library installs a handler for SIGTERM that prints a C++ stack
trace when it is imported; `install()` takes SIGTERM back, so it runs after that import and
again before each stage."""

from __future__ import annotations

import signal
import threading

from .errors import Terminated


def _terminate(signum, frame):
    raise Terminated()


def install() -> None:
    """Make SIGTERM raise Terminated in the main thread (no-op in other threads)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _terminate)
