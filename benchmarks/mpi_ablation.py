"""Multiplane images: ablations side by side on one capture's held-out views.

    .venv/bin/python benchmarks/mpi_ablation.py WORKDIR [NAME:param=value,param=value ...] [--renders DIR]

WORKDIR is a workdir whose last `ibr run` was `--method mpi` (it computed sfm, split, depth
and the mesh the MPIs' surfaces come from). Each configuration is the stage's parameters (MpiParams defaults) with its
overrides; the MPIs are fitted as the stage fits them (pipeline.methods.mpi.stage.fit_mpi),
rendered into the held-out views with the method's renderer and scored (PSNR, SSIM), and timed over 20
cameras of the workdir's fly-through at 640x360 (frames per second). Beside the held-out
PSNR, the training PSNR: each MPI alone on the views it was fitted to, their mean (a fit
that cannot reproduce its own photos underfits; one far above the held-out figure
overfits). Without configurations: the default, one MPI, no alpha priors, 64 planes, the
initialisation alone, the surfaces from the depth maps alone, and the plane sweep without
surfaces. Appends to
benchmarks/results/mpi_ablation.json with the fit time of each. With --renders, each
configuration's held-out renders are written as PNGs, to compare where two differ.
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

CONFIGS = [
    "default:",
    "one MPI:references=1",
    "no alpha priors:lambda_tv=0,lambda_sparsity=0",
    "64 planes:planes=64",
    "the initialisation only:iterations=0",
    "surfaces from the depth maps:surface=depth",
    "no surfaces (the plane sweep alone):surface_alpha=0",
]


def parse(config: str):
    """'NAME:param=value,param=value' -> (NAME, MpiParams): the values read and checked as
    `ibr run --set mpi.param=value` reads them."""
    from pipeline.core.config import parse_set
    from pipeline.core.params import build_params
    from pipeline.methods.mpi.stage import MpiParams

    name, _, sets = config.partition(":")
    overrides = {param: value for _, param, value in (parse_set(f"mpi.{item}") for item in filter(None, sets.split(",")))}
    return name, build_params("mpi", MpiParams, overrides)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("workdir", type=Path)
    ap.add_argument("configs", nargs="*", default=CONFIGS)
    ap.add_argument("--renders", type=Path, help="write each configuration's held-out renders to RENDERS/NAME/VIEW.png")
    a = ap.parse_args()

    import imageio.v3 as iio
    import torch

    from pipeline.core.cache import Cache
    from pipeline.core.memory import keep_freed_memory
    from pipeline.eval.metrics import score
    from pipeline.methods.mpi.render import MpiRenderer
    from pipeline.geometry.view_selection import spread_cameras
    from pipeline.methods.mpi.stage import ReferenceSurfaces, fit_mpi
    from benchmarks.render_speed import fly_through_cameras, frames_per_second
    from pipeline.stages.sfm import read_sfm
    from pipeline.stages.split import read_split

    torch.set_num_threads(2)
    keep_freed_memory()  # as run_pipeline does
    run = json.loads((a.workdir / "out" / "run.json").read_text())
    keys = {s["stage"]: s["key"] for s in run["stages"]}
    if run["config"].get("method") != "mpi" or not {"sfm", "split", "path"} <= keys.keys():
        # benchmarks/path_fidelity.py, for one, leaves a run.json of the stages up to the path
        sys.exit(f"{a.workdir}: its last run was not a whole `--method mpi` run (its stages: {', '.join(keys)}); "
                 f"run `ibr run PHOTOS --workdir {a.workdir} --method mpi` first")
    cache = Cache(a.workdir)
    sfm = read_sfm(cache.load("sfm", keys["sfm"]))
    split = read_split(cache.load("split", keys["split"]))
    # the depth maps and the mesh the stage seeds the MPIs' surfaces from (its last run's)
    surface_inputs = {s: cache.load(s, keys[s]) for s in ("depth", "mesh") if s in keys}
    if "depth" not in surface_inputs:
        print("no depth stage in the workdir's last run: the MPIs start from the plane sweep alone", flush=True)
    cams = [c for c in sfm.cameras if c.name in set(split.train)]
    # read once for every configuration: the training views' depth maps (any may be a
    # reference) and, where the last run had one, the mesh
    every_surface = None
    if "depth" in surface_inputs:
        every_surface = ReferenceSurfaces.read(surface_inputs, [c.name for c in cams])
    heldout = list(sfm.iter_views(split.test))
    path = fly_through_cameras(cache.load("path", keys["path"]), 20)
    background = np.full(3, 0.5, np.float32)
    rows = []
    for config in a.configs:
        name, p = parse(config)
        t0 = time.perf_counter()
        mpis = []
        fitted_views = []
        references = spread_cameras(cams, p.references)
        surfaces = None
        if every_surface is not None and p.surface_alpha > 0:
            if p.surface == "mesh" and every_surface.mesh is None:
                sys.exit(f"{name}: mpi.surface=mesh, but the workdir's last run computed no mesh")
            surfaces = every_surface if p.surface == "mesh" else ReferenceSurfaces(every_surface.depth)
        for k, r in enumerate(references):
            fitted = fit_mpi(sfm, cams, r, p, background, p.seed + k, surfaces)
            if fitted is not None:
                mpis.append(fitted[0])
                fitted_views.append(fitted[2]["views"])
        fit_s = time.perf_counter() - t0
        train_psnr = []
        for mpi, names in zip(mpis, fitted_views):
            alone = MpiRenderer([mpi], sfm.radius, blend=1, background=background)
            train_psnr += [score(np.clip(alone.render(cam).rgb, 0, 1).astype(np.float64), img.astype(np.float64))[0]
                           for cam, img in sfm.iter_views(names)]
        renderer = MpiRenderer(mpis, sfm.radius, background=background)
        scores = []
        if a.renders is not None:
            (a.renders / name).mkdir(parents=True, exist_ok=True)
        for cam, img in heldout:
            result = renderer.render(cam)
            scores.append(score(np.clip(result.rgb, 0, 1).astype(np.float64), img.astype(np.float64)))
            if a.renders is not None:
                iio.imwrite(a.renders / name / Path(cam.name).with_suffix(".png").name, result.to_uint8())
        fps = frames_per_second(renderer, path)
        row = {"config": name, "overrides": config.partition(":")[2], "mpis": len(mpis), "fit_s": round(fit_s, 1),
               "heldout_psnr": float(np.mean([s[0] for s in scores])), "heldout_ssim": float(np.mean([s[1] for s in scores])),
               "per_view_psnr": [round(s[0], 2) for s in scores],
               "train_psnr": round(float(np.mean(train_psnr)), 2), "fps_640x360": round(fps, 1), "workdir": str(a.workdir)}
        print(json.dumps(row), flush=True)
        rows.append(row)
    out = ROOT / "benchmarks" / "results" / "mpi_ablation.json"
    doc = json.loads(out.read_text()) if out.exists() else {"rows": []}
    stamp = time.strftime("%Y-%m-%d %H:%M")
    doc["rows"] += [{**r, "when": stamp, "command": "benchmarks/mpi_ablation.py " + " ".join(sys.argv[1:])} for r in rows]
    out.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
