"""3D Gaussian Splatting benchmarks: training speed by Gaussian count, quality per preset,
render speed.

    python benchmarks/gs_bench.py speed   [--counts 1500,12000,100000] [--kernels cpp,numba]
    python benchmarks/gs_bench.py quality [--presets fast,default,quality] [--captures sample,beer]
    python benchmarks/gs_bench.py render  WORKDIR

speed: a 24-view 480x360 synthetic capture (sample_data_gen, seed 0) through sfm; the SfM
points subsampled or jittered to each count and initialised as in training; 50
iterations without densification to let opacities and scales settle, then 30 timed
iterations, split into projection (+SH), binning, rasterizer forward, loss, rasterizer
backward, the rest of the backward pass (loss and projection, by autograd) and the
optimizer; once per CPU kernel implementation (the C++ kernels and the numba fallback),
side by side. quality: `ibr run --config PRESET --eval` on the 32-view sample capture (and
../shared/data/beer with --captures sample,beer) in a fresh workdir each; wall time, Gaussian count,
PSNR/SSIM and the peak resident memory of the run (/usr/bin/time). render: frames per second of the
trained Gaussians of WORKDIR at 640x360.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"


def machine() -> dict:
    import os

    return {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()}


def _capture(tmp: Path, views: int, width: int, height: int):
    from pipeline.core.config import build_config
    from pipeline.core.run import run_pipeline
    from sample_data_gen import generate

    photos = tmp / "capture"
    generate(photos, views=views, width=width, height=height, seed=0)
    _, arts = run_pipeline(photos, tmp / "work", build_config(None, (), {}), until="split", show_progress=False)
    return arts


def _points_at_count(xyz: np.ndarray, rgb: np.ndarray, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    if n <= len(xyz):
        idx = rng.choice(len(xyz), n, replace=False)
        return xyz[idx], rgb[idx]
    from scipy.spatial import cKDTree

    d, _ = cKDTree(xyz).query(xyz, k=2)
    reps = int(np.ceil(n / len(xyz)))
    idx = np.tile(np.arange(len(xyz)), reps)[:n]
    jitter = rng.normal(size=(n, 3)) * d[idx, 1:2] * 0.5
    return xyz[idx] + jitter, rgb[idx]


def speed(counts: list[int], kernels: list[str], iterations: int = 30, warmup: int = 50) -> dict:
    import os

    import torch

    from pipeline.methods.gs.stage import training_images
    from pipeline.stages.sfm import read_sfm

    out = {"machine": machine(), "torch_threads": torch.get_num_threads(), "capture": "sample_data_gen 24 views 480x360", "runs": []}
    with tempfile.TemporaryDirectory() as tmp:
        arts = _capture(Path(tmp), 24, 480, 360)
        sfm = read_sfm(arts["sfm"])
        xyz, rgb, _ = sfm.points
        cams, images, _ = training_images(arts["sfm"], arts["split"], 1.0)
        radius = sfm.radius
        for kernel in kernels:
            os.environ["IBR_RASTER_KERNELS"] = kernel  # read by every TileBins
            rng = np.random.default_rng(0)
            for n in counts:
                row = _speed_run(n, kernel, rng, xyz, rgb, cams, images, radius, iterations, warmup)
                out["runs"].append(row)
                print(json.dumps(row))
    return out


def _speed_run(n, kernel, rng, xyz, rgb, cams, images, radius, iterations, warmup) -> dict:
    """One timed training run with n Gaussians: s/iteration and its split by phase."""
    from pipeline.methods.gs import rasterize
    from pipeline.methods.gs.model import init_from_points
    from pipeline.methods.gs.train import Trainer
    from pipeline.render import BACKGROUND
    from pipeline.methods.gs.stage import GaussiansParams, train_config

    p = GaussiansParams(iterations=10**6, densify_from=10**6, opacity_reset_every=0, sh_increase_every=1, coarse_levels=0)
    pts, cols = _points_at_count(xyz, rgb, n, rng)
    tr = Trainer(train_config(p), init_from_points(pts, cols, 3), cams, images, 1.1 * radius, BACKGROUND)
    for _ in range(warmup):
        tr.train_step()
    for k in rasterize.PHASE_SECONDS:
        rasterize.PHASE_SECONDS[k] = 0.0
    for k in tr.timings:
        tr.timings[k] = 0.0
    t0 = time.perf_counter()
    for _ in range(iterations):
        tr.train_step()
    total = (time.perf_counter() - t0) / iterations
    ph = {k: v / iterations for k, v in rasterize.PHASE_SECONDS.items()}
    tm = {k: v / iterations for k, v in tr.timings.items()}
    split = {
        "projection": ph["projection"],
        "binning": ph["binning"],
        "forward": ph["forward"],
        "loss": tm["loss"],
        "backward_rasterizer": ph["backward"],
        "backward_loss_and_projection": tm["backward"] - ph["backward"],
        "optimizer": tm["optimizer"],
    }
    return {"kernels": kernel, "gaussians": tr.count, "seconds_per_iteration": round(total, 4), "split_s": {k: round(v, 4) for k, v in split.items()}}


def quality(presets: list[str], names: list[str]) -> dict:
    out = {"machine": machine(), "runs": []}
    captures = []
    with tempfile.TemporaryDirectory() as tmp:
        if "sample" in names:
            sample = Path(tmp) / "sample"
            subprocess.run([sys.executable, "-m", "pipeline.cli", "sample", str(sample)], check=True, capture_output=True)
            captures.append(("sample", sample))
        for name in names:
            if name != "sample":
                b = ROOT.parent / "shared" / "data" / name
                if not b.is_dir():
                    raise SystemExit(f"{b} is absent")
                captures.append((name, b))
        for name, photos in captures:
            for preset in presets:
                wd = Path(tmp) / f"w-{name}-{preset}"
                t0 = time.perf_counter()
                # /usr/bin/time -f %M: the run's own peak resident set size in KiB
                cmd = [sys.executable, "-m", "pipeline.cli", "run", str(photos), "--workdir", str(wd), "--config", preset, "--method", "gs", "--eval"]
                res = subprocess.run(["/usr/bin/time", "-f", "PEAK_KB %M", *cmd], capture_output=True, text=True)
                wall = time.perf_counter() - t0
                if res.returncode != 0:
                    print(res.stdout[-2000:], res.stderr[-2000:])
                    raise SystemExit(f"{name}/{preset} failed")
                peak = int(res.stderr.rsplit("PEAK_KB", 1)[1].split()[0])
                metrics = json.loads((wd / "out" / "metrics.json").read_text())
                run = json.loads((wd / "out" / "run.json").read_text())
                g = next(s for s in run["stages"] if s["stage"] == "gaussians")
                info = json.loads((wd / "cache" / "gaussians" / g["key"] / "gaussians.json").read_text())
                row = {
                    "capture": name,
                    "preset": preset,
                    "wall_seconds": round(wall, 1),
                    "train_seconds": info["train_seconds"],
                    "seconds_per_iteration": info["seconds_per_iteration"],
                    "iterations": info["iterations"],
                    "gaussians": info["count"],
                    "peak_rss_mb": round(peak / 1024, 1),
                    "heldout": {k: metrics["heldout"][k] for k in ("psnr", "ssim", "count")},
                    "novel": {k: metrics["novel"][k] for k in ("psnr", "ssim", "count")} if metrics.get("novel") else None,
                    "stage_seconds": {s["stage"]: s["seconds"] for s in run["stages"]},
                }
                out["runs"].append(row)
                print(json.dumps(row))
    return out


def render_speed(workdir: Path, frames: int = 30) -> dict:
    from pipeline.core.cache import Cache
    from pipeline.core.registry import get_method
    from pipeline.stages.sfm import read_sfm

    run = json.loads((workdir / "out" / "run.json").read_text())
    keys = {s["stage"]: s["key"] for s in run["stages"]}
    cache = Cache(workdir)
    arts = {n: cache.load(n, keys[n]) for n in ("gaussians", "sfm")}
    proxy = get_method("gs").load_renderer(arts)
    cams = read_sfm(arts["sfm"]).cameras
    cams = [_resized(c, 640, 360) for c in cams]
    proxy.render(cams[0])
    t0 = time.perf_counter()
    for i in range(frames):
        proxy.render(cams[i % len(cams)])
    fps = frames / (time.perf_counter() - t0)
    out = {"machine": machine(), "gaussians": int(proxy.means.shape[0]), "size": [640, 360], "fps": round(fps, 2)}
    print(json.dumps(out))
    return out


def _resized(cam, width: int, height: int):
    """The camera with the same centre and field of view along x at another size (the
    aspect ratio may change: cy is rescaled by height)."""
    from pipeline.geometry.camera import Camera

    K = cam.K.copy()
    s = width / cam.width
    K[0] *= s
    K[1, 1] *= s
    K[1, 2] = cam.K[1, 2] * height / cam.height
    return Camera(K, cam.R, cam.t, width, height, cam.name)


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--counts", default="1500,12000,100000")
    s.add_argument("--kernels", default="cpp,numba", help="CPU kernel implementations to time, comma-separated")
    q = sub.add_parser("quality")
    q.add_argument("--presets", default="fast,default,quality")
    q.add_argument("--captures", default="sample", help="sample and/or names under ../shared/data, comma-separated")
    r = sub.add_parser("render")
    r.add_argument("workdir", type=Path)
    a = ap.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    if a.cmd == "speed":
        res = speed([int(c) for c in a.counts.split(",")], a.kernels.split(","))
    elif a.cmd == "quality":
        res = quality(a.presets.split(","), a.captures.split(","))
    else:
        res = render_speed(a.workdir)
    res["command"] = " ".join(["python", "benchmarks/gs_bench.py", *sys.argv[1:]])
    (RESULTS / f"gs_{a.cmd}.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
