"""The README's screenshots: a workdir's report page and its viewer, in headless Chromium.

    .venv/bin/python benchmarks/screenshots.py WORKDIR [--out docs]

Writes OUT/report.jpg (the top of out/report.html) and OUT/viewer.jpg (`ibr view` of the
same workdir, WebGL in software through SwiftShader), each at most 1000 px wide.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _save(png: Path, out: Path, crop_height: int | None = None) -> None:
    img = cv2.imread(str(png))
    if img is None:
        raise SystemExit(f"no screenshot was written for {out.name}")
    if crop_height:
        img = img[:crop_height]
    s = min(1.0, 1000 / img.shape[1])
    img = cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    cv2.imwrite(str(out), img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    print(f"{out} {img.shape[1]}x{img.shape[0]} {out.stat().st_size // 1024} KB")


def main() -> None:
    from browser import FLAGS, chromium

    from pipeline.viewer.server import Viewer

    ap = argparse.ArgumentParser()
    ap.add_argument("workdir", type=Path)
    ap.add_argument("--out", type=Path, default=ROOT / "docs")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        report = (a.workdir / "out" / "report.html").resolve()
        subprocess.run([chromium(), *FLAGS, f"--user-data-dir={tmp / 'p1'}", "--virtual-time-budget=8000", "--window-size=1280,1600",
                        f"--screenshot={tmp / 'report.png'}", report.as_uri()], capture_output=True, timeout=120)
        _save(tmp / "report.png", a.out / "report.jpg")
        viewer = Viewer(a.workdir, port=_free_port())
        try:
            subprocess.run([chromium(), *FLAGS, "--use-gl=swiftshader", "--enable-unsafe-swiftshader", f"--user-data-dir={tmp / 'p2'}",
                            "--window-size=1280,800", "--virtual-time-budget=20000", f"--screenshot={tmp / 'viewer.png'}", viewer.url],
                           capture_output=True, timeout=180)
        finally:
            viewer.stop()
        _save(tmp / "viewer.png", a.out / "viewer.jpg")


if __name__ == "__main__":
    main()
