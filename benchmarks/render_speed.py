"""Render speed of a method's renderer at 640x360 on a workdir's path.

    .venv/bin/python benchmarks/render_speed.py WORKDIR [--frames 30]

WORKDIR holds a finished `ibr run` (any method); the proxy is loaded from its last run.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def fly_through_cameras(path_artifact, frames: int) -> list:
    """Up to `frames` cameras spread along a path artifact's fly-through, at 640x360."""
    from pipeline.stages.path import load_path

    cams, _ = load_path(path_artifact)
    return [c.scaled(640, 360) for c in cams[:: max(1, len(cams) // frames)][:frames]]


def frames_per_second(renderer, cams: list) -> float:
    """Renders per second over `cams`, after one render to warm the kernels."""
    renderer.render(cams[0])
    t0 = time.perf_counter()
    for c in cams:
        renderer.render(c)
    return len(cams) / (time.perf_counter() - t0)


def main():
    from pipeline.core.cache import Cache
    from pipeline.core.registry import get_method
    ap = argparse.ArgumentParser()
    ap.add_argument("workdir")
    ap.add_argument("--frames", type=int, default=30)
    a = ap.parse_args()
    wd = Path(a.workdir)
    doc = json.loads((wd / "out" / "run.json").read_text())
    method = get_method(doc["config"]["method"])
    proxy_stage = method.proxy.name
    cache = Cache(wd)
    arts = {s["stage"]: cache.load(s["stage"], s["key"]) for s in doc["stages"]}
    proxy = method.load_renderer(arts)
    cams = fly_through_cameras(arts["path"], a.frames)
    fps = frames_per_second(proxy, cams)
    params = doc["config"]["params"].get(proxy_stage, {})
    print(json.dumps({"method": method.name, "params": params, "fps_640x360": round(fps, 2), "frames": len(cams)}))


if __name__ == "__main__":
    main()
