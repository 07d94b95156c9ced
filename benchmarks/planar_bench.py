"""Planar proxy: held-out and novel-view quality, render speed at 640x360.

    .venv/bin/python benchmarks/planar_bench.py [--sample DIR] [--out benchmarks/results/planar.json]

Quality on the sample capture (held-out + novel) and on ../shared/data/beer (held-out);
render speed: frames per second of the planar renderer at 640x360 on the sample path.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

IBR = [sys.executable, "-m", "pipeline.cli"]


def run(*args):
    subprocess.run([*IBR, *map(str, args)], check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def metrics(wd: Path) -> dict:
    m = json.loads((wd / "out" / "metrics.json").read_text())
    return {k: (None if m[k] is None else {"psnr": m[k]["psnr"], "ssim": m[k]["ssim"], "count": m[k]["count"]}) for k in ("heldout", "novel")}


def render_fps(wd: Path, width: int = 640, height: int = 360, frames: int = 60) -> float:
    from pipeline.core.cache import Cache
    from pipeline.core.registry import get_method
    from pipeline.stages.path import load_path

    doc = json.loads((wd / "out" / "run.json").read_text())
    keys = {s["stage"]: s["key"] for s in doc["stages"]}
    cache = Cache(wd)
    arts = {n: cache.load(n, keys[n]) for n in ("sfm", "planar", "path")}
    proxy = get_method("planar").load_renderer(arts)
    cams, _ = load_path(arts["path"])
    cams = [c.scaled(width, height) for c in cams[:: max(1, len(cams) // frames)][:frames]]
    proxy.render(cams[0])
    t0 = time.perf_counter()
    for c in cams:
        proxy.render(c)
    return len(cams) / (time.perf_counter() - t0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sample", help="an existing sample capture (default: generate one)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "planar.json"))
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="ibr-planar-"))
    sample = Path(a.sample) if a.sample else tmp / "sample"
    if not a.sample:
        run("sample", sample)
    res = {}
    wd = tmp / "w_sample"
    run("run", sample, "--workdir", wd, "--method", "planar", "--eval")
    res["sample"] = metrics(wd)
    res["render_fps_640x360"] = render_fps(wd)
    beer = ROOT.parent / "shared" / "data" / "beer"
    if beer.is_dir():
        wb = tmp / "w_beer"
        run("run", beer, "--workdir", wb, "--method", "planar", "--eval")
        res["beer"] = metrics(wb)
        res["beer_sfm"] = json.loads(next((wb / "cache" / "sfm").glob("*/artifact.json")).read_text())["data"]
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
