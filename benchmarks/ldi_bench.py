"""Layered depth images: quality with one layer (Chen & Williams warping) and with the
full LDI, on the pixels hidden in the reference, render speed and memory.

    python benchmarks/ldi_bench.py PHOTOS WORKDIR [--set stage.param=value ...]

Runs `--method ldi --eval` for ldi.layers=1 and the default layers in WORKDIR (depth is
computed there once, or reused). For every held-out and novel view it also renders both
LDIs and scores them on the mask of pixels where the full LDI shows a layer behind the
reference's front surface (pixels hidden in the reference view), where the layers must
win. Render speed: frames per second at 640x360 over the training cameras.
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


def masked_psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float | None:
    if mask.sum() < 50:
        return None
    mse = float(np.mean((a[mask] - b[mask]) ** 2))
    return 10 * np.log10(1.0 / max(mse, 1e-12))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("photos", type=Path)
    ap.add_argument("workdir", type=Path)
    ap.add_argument("--set", dest="sets", action="append", default=[])
    a = ap.parse_args()

    from pipeline.core.config import build_config
    from pipeline.core.registry import get_method
    from pipeline.core.run import run_pipeline
    from pipeline.io.images import read_rgb_float
    from pipeline.stages.evaluate import novel_cameras
    from pipeline.stages.ingest import read_manifest
    from pipeline.stages.sfm import read_sfm
    from pipeline.stages.split import read_split

    full_layers = 4
    arts, metrics, seconds = {}, {}, {}
    for layers in (1, full_layers):
        cfg = build_config(None, tuple(a.sets) + (f"ldi.layers={layers}",), {("run", "method"): "ldi"})
        t0 = time.perf_counter()
        records, art = run_pipeline(a.photos, a.workdir, cfg, with_eval=True, show_progress=False)
        seconds[layers] = {r.stage: round(r.seconds, 2) for r in records}
        arts[layers] = art
        metrics[layers] = json.loads((a.workdir / "out" / "metrics.json").read_text())
    proxies = {n: get_method("ldi").load_renderer(arts[n]) for n in arts}
    sfm = read_sfm(arts[1]["sfm"])
    jobs = [(sfm.camera(n), str(sfm.image_path(n))) for n in read_split(arts[1]["split"]).test]
    jobs += novel_cameras(read_manifest(arts[1]["ingest"]), sfm.cameras)
    hidden = {1: [], full_layers: []}
    shares = []
    for cam, img in jobs:
        truth = read_rgb_float(img)
        if truth.shape[:2] != (cam.height, cam.width):
            cam = cam.scaled(truth.shape[1], truth.shape[0])
        full, shown_layer = proxies[full_layers].render_with_layers(cam)
        mask = shown_layer >= 1
        shares.append(float(mask.mean()))
        one = proxies[1].render(cam)
        for n, res in ((1, one), (full_layers, full)):
            v = masked_psnr(res.rgb, truth, mask)
            if v is not None:
                hidden[n].append(v)
    # render speed at 640x360
    from benchmarks.gs_bench import _resized

    frames = [_resized(c, 640, 360) for c in sfm.cameras]
    proxies[full_layers].render(frames[0])
    t0 = time.perf_counter()
    for c in frames:
        proxies[full_layers].render(c)
    fps = len(frames) / (time.perf_counter() - t0)
    info = json.loads(arts[full_layers]["ldi"].file("ldi.json").read_text())
    out = {
        "command": " ".join(["python", "benchmarks/ldi_bench.py", *sys.argv[1:]]),
        "photos": str(a.photos),
        "layers_1": {k: {m: metrics[1][k][m] for m in ("psnr", "ssim", "count")} for k in ("heldout", "novel") if metrics[1].get(k)},
        f"layers_{full_layers}": {k: {m: metrics[full_layers][k][m] for m in ("psnr", "ssim", "count")} for k in ("heldout", "novel") if metrics[full_layers].get(k)},
        "hidden_mask_share": float(np.mean(shares)),
        "hidden_psnr": {f"layers_{n}": (float(np.mean(v)) if v else None) for n, v in hidden.items()},
        "hidden_views": len(hidden[full_layers]),
        "render_fps_640x360": round(fps, 2),
        "reference_bytes": [r["bytes"] for r in info["references"]],
        "reference_size": [info["references"][0]["camera"]["width"], info["references"][0]["camera"]["height"]],
        "ldi_seconds": {n: s.get("ldi") for n, s in seconds.items()},
    }
    print(json.dumps(out, indent=1))
    name = a.photos.name if a.photos.name != "sample" else "sample"
    (ROOT / "benchmarks" / "results" / f"ldi_{name}.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
