"""Headless Chromium for the tests that look at pages: found, or installed from Debian's
packages where apt is available and the tests run as root (as on CI); else the test is
skipped with the reason."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import tempfile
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
        with _apt_lock():  # test workers run side by side (pytest -n): one installs, the others wait and find it
            path = shutil.which("chromium") or _apt_install_chromium()
        if path:
            return path
    pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium) and cannot be installed here (needs root and apt)")


@contextlib.contextmanager
def _apt_lock():
    import fcntl

    with open(Path(tempfile.gettempdir()) / "ibr-tests-apt.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def _apt_install_chromium() -> str | None:
    res = subprocess.run(["apt-get", "install", "-y", "-q", "chromium"], capture_output=True, text=True,
                         env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"}, timeout=900)
    if res.returncode != 0:  # the package lists may be missing on a fresh machine
        subprocess.run(["apt-get", "update", "-q"], capture_output=True, timeout=600)
        subprocess.run(["apt-get", "install", "-y", "-q", "chromium"], capture_output=True, timeout=900)
    return shutil.which("chromium")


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


def live_screenshot(url: str, path: Path, profile: Path, ready, size: tuple[int, int] = (1000, 700), deadline_s: float = 150.0,
                    poll_s: float = 2.0, extra: tuple[str, ...] = ()):
    """Screenshots of a live page (one that keeps drawing, as a WebGL viewer does), taken
    every `poll_s` seconds of real time over the DevTools protocol until `ready(image)`
    holds or `deadline_s` passes; the last one is written to `path` and returned as a BGR
    array (H, W, 3) uint8. Real time, not --virtual-time-budget: virtual time is spent one
    animation frame at a time, so a page drawing in software takes longer the slower the
    machine, without bound."""
    import base64
    import json
    import time
    import urllib.request

    import cv2
    import numpy as np
    from websockets.sync.client import connect

    profile.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([chromium(), *FLAGS, *extra, f"--user-data-dir={profile}", f"--window-size={size[0]},{size[1]}",
                             "--remote-debugging-port=0", "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + deadline_s
    try:
        port_file = profile / "DevToolsActivePort"  # Chromium writes its port here once it listens
        while not (port_file.is_file() and port_file.read_text().strip()):
            assert time.monotonic() < end and proc.poll() is None, "Chromium did not start its DevTools server"
            time.sleep(0.2)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=30) as r:
            page = next(t for t in json.load(r) if t["type"] == "page")
        with connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=30) as ws:
            ids = iter(range(1, 1 << 30))

            def call(method: str, **params):
                i = next(ids)
                ws.send(json.dumps({"id": i, "method": method, "params": params}))
                while True:  # skip events; answers carry their request's id
                    msg = json.loads(ws.recv(timeout=max(5.0, end - time.monotonic())))
                    if msg.get("id") == i:
                        assert "error" not in msg, msg["error"]
                        return msg["result"]

            call("Page.navigate", url=url)
            img = None
            while time.monotonic() < end:
                time.sleep(poll_s)
                png = base64.b64decode(call("Page.captureScreenshot", format="png")["data"])
                img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
                if img is not None and ready(img):
                    break
        if img is not None:
            cv2.imwrite(str(path), img)
        return img
    finally:
        proc.kill()
        proc.wait()
