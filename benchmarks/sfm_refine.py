"""The sfm stage's final robust adjustment: solver options against time and the poses'
accuracy (issue 17).

    .venv/bin/python benchmarks/sfm_refine.py WORKDIR TRUTH.json [--db DB] [--variants a,b]

WORKDIR holds a finished `ibr run ... --until ingest` (or further) of a capture with true
cameras. Extraction and matching run once into DB (as benchmarks/sfm_mapping.py does, and
reused from there), the stage's incremental mapping once; then each variant runs the
stage's final adjustment (`refine`) on a copy of the mapped model with the bundle
adjustments' Ceres options changed as the variant says. Per variant: seconds of each of
refine's steps, median and largest rotation error after a Sim3 alignment of the centres,
and the principal-point decision. Appends to benchmarks/results/sfm_refine.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
OUT = ROOT / "benchmarks" / "results" / "sfm_refine.json"

# variant -> {option path in pycolmap.BundleAdjustmentOptions: value}
VARIANTS = {
    "default": {},
    "iterations_50": {"ceres.solver_options.max_num_iterations": 50},
    "iterations_25": {"ceres.solver_options.max_num_iterations": 25},
    "function_tolerance_1e-5": {"ceres.solver_options.function_tolerance": 1e-5},
}


def set_option(opts, path: str, value) -> None:
    *parents, leaf = path.split(".")
    target = opts
    for name in parents:
        target = getattr(target, name)
    setattr(target, leaf, value)


def main():
    import pycolmap

    from pipeline.core.cache import Cache
    from pipeline.core.progress import StageProgress
    from pipeline.core.stage import StageContext
    from pipeline.eval.poses import load_gt_cameras, pose_errors
    from pipeline.geometry.camera import cameras_from_reconstruction
    from pipeline.io import glog
    from pipeline.stages.ingest import read_manifest
    from pipeline.stages.sfm import refine as refine_module
    from pipeline.stages.sfm import stage as sfm
    from pipeline.stages.sfm.refine import RefineOptions, refine

    ap = argparse.ArgumentParser()
    ap.add_argument("workdir", type=Path)
    ap.add_argument("truth", type=Path)
    ap.add_argument("--db", type=Path, help="[default: WORKDIR/mapping_bench.db]")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    a = ap.parse_args()
    glog.quiet()
    doc = json.loads((a.workdir / "out" / "run.json").read_text())
    cache = Cache(a.workdir)
    ingest = next(cache.load(s["stage"], s["key"]) for s in doc["stages"] if s["stage"] == "ingest")
    manifest = read_manifest(ingest)
    params = sfm.SfmParams()
    truth = load_gt_cameras(a.truth)
    db = a.db or a.workdir / "mapping_bench.db"
    stage_ba_options = refine_module.ba_options
    with tempfile.TemporaryDirectory() as tmp:
        ctx = StageContext(stage="sfm", params=params, inputs={"ingest": ingest}, out=Path(tmp), progress=StageProgress("sfm", enabled=False))
        reader, fixed = sfm.reader_options(params, manifest)
        if not db.exists():
            t0 = time.perf_counter()
            pycolmap.set_random_seed(params.seed)
            work = Path(tmp) / "match"
            work.mkdir()
            priors, matcher = sfm.match_into_database(ctx, work / "database.db", manifest, work, reader, fixed)
            shutil.copy(work / "database.db", db)
            Path(f"{db}.json").write_text(json.dumps({"focal_priors": priors, "matcher": matcher, "seconds": time.perf_counter() - t0}))
            print(f"extraction and matching ({matcher}): {time.perf_counter() - t0:.0f} s", flush=True)
        meta = json.loads(Path(f"{db}.json").read_text())
        priors = {int(k): v for k, v in meta["focal_priors"].items()}
        run = Path(tmp) / "map"
        run.mkdir()
        shutil.copy(db, run / "database.db")
        t0 = time.perf_counter()
        mapped = sfm.map_database(ctx, run / "database.db", manifest.images_dir, run / "mapping", fixed, len(manifest.photos))
        print(f"mapping: {time.perf_counter() - t0:.0f} s, {mapped.num_reg_images()} registered", flush=True)
        for name in a.variants.split(","):

            def ba_options(*args, _changes=VARIANTS[name], **kwargs):
                ba = stage_ba_options(*args, **kwargs)
                for path, value in _changes.items():
                    set_option(ba, path, value)
                return ba

            refine_module.ba_options = ba_options
            outcome = {}
            t0 = time.perf_counter()
            rec = refine(pycolmap.Reconstruction(mapped), RefineOptions(
                loss=params.refine_loss, loss_scale=params.refine_loss_scale, refine_intrinsics=not fixed,
                principal_point=params.refine_principal_point, focal_priors=priors), outcome=outcome)
            t_refine = time.perf_counter() - t0
            errs = pose_errors(cameras_from_reconstruction(rec), truth)
            row = {
                "date": time.strftime("%Y-%m-%d"), "capture": str(a.workdir), "photos": len(manifest.photos), "matcher": meta["matcher"],
                "variant": name, "options": VARIANTS[name], "refine_s": round(t_refine, 1), "steps_s": outcome.get("seconds"),
                "registered": errs["registered"], "median_rotation_deg": round(errs["median_rotation_deg"], 5),
                "max_rotation_deg": round(errs["max_rotation_deg"], 5), "principal_point": outcome.get("principal_point"),
                "principal_point_sigma": outcome.get("principal_point_sigma"),
            }
            print(json.dumps(row), flush=True)
            rows = json.loads(OUT.read_text()) if OUT.exists() else []
            OUT.write_text(json.dumps([*rows, row], indent=1))
        refine_module.ba_options = stage_ba_options


if __name__ == "__main__":
    main()
