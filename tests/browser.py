"""Headless Chromium for the tests that look at pages: found, or installed from Debian's
packages where apt is available and the tests run as root (as on CI); else the test is
skipped with the reason."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
    "--disable-sync", "--no-first-run", "--hide-scrollbars", "--autoplay-policy=no-user-gesture-required",
]


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    if os.geteuid() == 0 and shutil.which("apt-get"):
        res = subprocess.run(["apt-get", "install", "-y", "-q", "chromium"], capture_output=True, text=True,
                             env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"}, timeout=900)
        if res.returncode != 0:  # the package lists may be missing on a fresh machine
            subprocess.run(["apt-get", "update", "-q"], capture_output=True, timeout=600)
            subprocess.run(["apt-get", "install", "-y", "-q", "chromium"], capture_output=True, timeout=900)
        path = shutil.which("chromium")
        if path:
            return path
    pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium) and cannot be installed here (needs root and apt)")


def dump_dom(url: str, profile: Path, budget_ms: int = 8000) -> tuple[str, str]:
    """The page's DOM after its scripts ran for `budget_ms` of virtual time, and Chromium's
    log (console messages appear there as CONSOLE lines)."""
    res = subprocess.run(
        [chromium(), *FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}", "--enable-logging=stderr", "--v=0", "--dump-dom", url],
        capture_output=True, text=True, timeout=120,
    )
    return res.stdout, res.stderr


def screenshot(url: str, path: Path, profile: Path, size: str = "1280,2000", budget_ms: int = 8000) -> Path:
    subprocess.run(
        [chromium(), *FLAGS, f"--user-data-dir={profile}", f"--virtual-time-budget={budget_ms}", f"--window-size={size}", f"--screenshot={path}", url],
        capture_output=True, text=True, timeout=120,
    )
    return path
