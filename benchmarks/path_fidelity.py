"""What the fly-through shows against the truth: the video's frames of a synthetic room
capture scored against the scene ray-cast at the same cameras.

    .venv/bin/python benchmarks/path_fidelity.py CAPTURE WORKDIR --seed S --method M
        [--set stage.param=value ...] [--frames 24] [--save DIR]

CAPTURE is `ibr sample CAPTURE --seed S` (the room scene; S must be the seed it was made
with: the scene is drawn again from it). Runs (or reuses) `ibr run CAPTURE --workdir
WORKDIR --method M` up to the proxy and the path, moves `--frames` evenly spaced path cameras into the
true frame (the similarity that takes the SfM camera centres to the true ones, as the
evaluation does for novel views, reversed), renders the method there and the scene there,
and prints PSNR / SSIM per frame and their mean. The held-out and novel views are single
poses; the path is the set of views a user actually watches. Appends to
benchmarks/results/path_fidelity.json; --save writes side-by-side PNGs. --path-views A:B
flies a path through the registered views A..B-1 only (a video of part of the capture).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> None:
    from pipeline.core.config import build_config
    from pipeline.core.registry import get_method
    from pipeline.core.run import run_pipeline
    from pipeline.eval.metrics import score
    from pipeline.geometry.transforms import umeyama
    from pipeline.stages.evaluate import truth_pairs
    from pipeline.stages.ingest import read_manifest
    from pipeline.stages.path import load_path
    from pipeline.stages.sfm import read_sfm
    from sample_data_gen.scene import scene_renderer

    ap = argparse.ArgumentParser()
    ap.add_argument("capture", type=Path)
    ap.add_argument("workdir", type=Path)
    ap.add_argument("--seed", type=int, required=True, help="the seed the capture was made with")
    ap.add_argument("--method", required=True)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--config", default=None, help="a preset or TOML (as ibr run --config)")
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--save", type=Path, default=None)
    ap.add_argument("--path-views", default=None, metavar="A:B",
                    help="fly along the registered views A..B-1 only (sorted names): their cameras as the keyframes of a path.kind=file path")
    a = ap.parse_args()

    if a.path_views:
        a.sets += _keyframes_of_views(a, build_config(a.config, tuple(a.sets), {("run", "method"): a.method}))
    cfg = build_config(a.config, tuple(a.sets), {("run", "method"): a.method})
    method = get_method(a.method)
    _, art = run_pipeline(a.capture, a.workdir, cfg, until=method.proxy.name, show_progress=False)
    art = {**art, **run_pipeline(a.capture, a.workdir, cfg, until="path", show_progress=False)[1]}
    pairs = truth_pairs(read_manifest(art["ingest"]), read_sfm(art["sfm"]).cameras)
    to_true = umeyama(np.array([e.center for e, _ in pairs]), np.array([t.center for _, t in pairs]))  # SfM -> true
    path, _ = load_path(art["path"])
    picks = np.linspace(0, len(path) - 1, min(a.frames, len(path))).round().astype(int)
    renderer = method.load_renderer(art)
    scene = scene_renderer(a.seed)
    if a.save:
        a.save.mkdir(parents=True, exist_ok=True)
    rows = []
    t0 = time.perf_counter()
    for i in picks:
        rgb, _ = scene.render(to_true.apply_to_camera(path[i]))
        expected = rgb.astype(np.float32) / 255.0
        result = renderer.render(path[i])
        psnr, ssim = score(result.rgb, expected)
        rows.append({"frame": int(i), "psnr": psnr, "ssim": ssim})
        if a.save:
            import cv2

            pair = np.concatenate([result.to_uint8(), rgb], axis=1)
            cv2.imwrite(str(a.save / f"frame_{i:05d}.png"), cv2.cvtColor(pair, cv2.COLOR_RGB2BGR))
    out = {
        "command": " ".join(["python", "benchmarks/path_fidelity.py", *sys.argv[1:]]),
        "method": a.method, "sets": a.sets, "config": a.config, "frames": len(rows),
        "psnr": float(np.mean([r["psnr"] for r in rows])), "ssim": float(np.mean([r["ssim"] for r in rows])),
        "worst_psnr": float(min(r["psnr"] for r in rows)), "seconds": round(time.perf_counter() - t0, 1),
        "when": time.strftime("%Y-%m-%d %H:%M"), "rows": rows,
    }
    print(f"{a.method} {' '.join(a.sets)}: path PSNR {out['psnr']:.2f} / SSIM {out['ssim']:.3f} over {len(rows)} frames (worst {out['worst_psnr']:.2f})")
    results = ROOT / "benchmarks" / "results" / "path_fidelity.json"
    doc = json.loads(results.read_text()) if results.exists() else {"rows": []}
    doc["rows"].append(out)
    results.write_text(json.dumps(doc, indent=1))


def _keyframes_of_views(a, cfg) -> list[str]:
    """Write WORKDIR/keyframes_A_B.json from the SfM cameras of views A..B-1 (sorted
    names); the --set arguments that fly the path through them."""
    from pipeline.core.run import run_pipeline
    from pipeline.stages.sfm import read_sfm
    from pipeline.viewer.keyframes import Keyframe, save_keyframes

    first, last = (int(x) for x in a.path_views.split(":"))
    _, art = run_pipeline(a.capture, a.workdir, cfg, until="sfm", show_progress=False)
    cams = sorted(read_sfm(art["sfm"]).cameras, key=lambda c: c.name)[first:last]
    keys = [Keyframe(c.camera_to_world, c.fov_y_deg) for c in cams]
    out = save_keyframes(a.workdir / f"keyframes_{first}_{last}.json", keys)
    return ["path.kind=file", f"path.file={out}"]


if __name__ == "__main__":
    main()
