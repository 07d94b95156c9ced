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


def main():
    from pipeline.core.cache import Cache
    from pipeline.core.registry import get_method
    from pipeline.stages.path import load_path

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
    cams, _ = load_path(arts["path"])
    step = max(1, len(cams) // a.frames)
    cams = [c.scaled(640, 360) for c in cams[::step][: a.frames]]
    proxy.render(cams[0])
    t0 = time.perf_counter()
    for c in cams:
        proxy.render(c)
    fps = len(cams) / (time.perf_counter() - t0)
    params = doc["config"]["params"].get(proxy_stage, {})
    print(json.dumps({"method": method.name, "params": params, "fps_640x360": round(fps, 2), "frames": len(cams)}))


if __name__ == "__main__":
    main()
