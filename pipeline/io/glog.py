"""Keeping COLMAP's glog INFO messages off the console: the stages report what matters.

pycolmap's logging flags set glog's level, but some of its calls turn INFO back on for the
process (`pycolmap.bundle_adjustment` leaves minloglevel at 0 and prints its banner and
timer; `stereo_fusion` logs its options). `info_dropped()` runs such calls with file
descriptor 2 sent to a temporary file, passes everything but glog's INFO lines on to stderr
afterwards, and sets the level back.
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
from contextlib import contextmanager

INFO_LINE = re.compile(rb"^I\d{8} [\d:.]+ +\d+ \S+:\d+\] ")


def quiet() -> None:
    """glog: errors only, no verbose messages."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    pycolmap.logging.verbose_level = 0


@contextmanager
def stderr_to(file):
    """Within the block, file descriptor 2 (where glog writes) goes to the open binary
    `file`."""
    sys.stderr.flush()
    saved = os.dup(2)
    os.dup2(file.fileno(), 2)
    try:
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)
        os.close(saved)


@contextmanager
def info_dropped():
    """Within the block, glog INFO lines written to stderr (fd 2) are dropped; warnings,
    errors and anything else still reach stderr, after the block. quiet() again at its end."""
    with tempfile.TemporaryFile() as captured:
        try:
            with stderr_to(captured):
                yield
        finally:
            quiet()
            captured.seek(0)
            kept = b"".join(line for line in captured.read().splitlines(keepends=True) if not INFO_LINE.match(line))
            if kept:
                sys.stderr.write(kept.decode(errors="replace"))
                sys.stderr.flush()
