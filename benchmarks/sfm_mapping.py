"""Incremental mapping's options against its time and the poses' accuracy (issue 17).

    .venv/bin/python benchmarks/sfm_mapping.py WORKDIR TRUTH.json [--db DB] [--variants a,b]

WORKDIR holds a finished `ibr run ... --until ingest` (or further) of a capture with true
cameras. The sfm stage's feature extraction and matching run once into DB (kept, and
reused when it exists, with the EXIF focal priors beside it as DB.json); then each variant
maps a copy of it with the stage's incremental options changed as the variant says, and
the stage's final robust adjustment follows, as in the stage. Per variant: mapping and
adjustment seconds, registered photos, median rotation error after a Sim3 alignment of
the centres. Results are appended to benchmarks/results/sfm_mapping.json.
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
OUT = ROOT / "benchmarks" / "results" / "sfm_mapping.json"

# variant -> {option path in IncrementalPipelineOptions: value}
VARIANTS = {
    "default": {},
    "ignore_redundant": {"mapper.ba_global_ignore_redundant_points3D": True},
    "global_ratio_1.4": {"ba_global_frames_ratio": 1.4, "ba_global_points_ratio": 1.4},
    "global_iter_20": {"ba_global_max_num_iterations": 20, "ba_global_max_refinements": 2},
    "ignore_redundant+ratio_1.4": {
        "mapper.ba_global_ignore_redundant_points3D": True, "ba_global_frames_ratio": 1.4, "ba_global_points_ratio": 1.4,
    },
    # COLMAP runs its adjustments with Ceres' function tolerance at 0 (to the iteration cap)
    "global_ftol_1e-6": {"ba_global_function_tolerance": 1e-6},
    "ftol_1e-6": {"ba_global_function_tolerance": 1e-6, "ba_local_function_tolerance": 1e-6},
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
        for name in a.variants.split(","):
            run = Path(tmp) / name
            run.mkdir()
            shutil.copy(db, run / "database.db")
            opts = sfm.incremental_options(params, fixed)
            for path, value in VARIANTS[name].items():
                set_option(opts, path, value)
            t0 = time.perf_counter()
            rec = sfm.map_database(ctx, run / "database.db", manifest.images_dir, run / "mapping", fixed, len(manifest.photos), options=opts)
            t_map = time.perf_counter() - t0
            mapped = pose_errors(cameras_from_reconstruction(rec), truth)
            t0 = time.perf_counter()
            rec = refine(rec, RefineOptions(loss=params.refine_loss, loss_scale=params.refine_loss_scale, refine_intrinsics=not fixed,
                                            principal_point=params.refine_principal_point, focal_priors=priors))
            t_refine = time.perf_counter() - t0
            errs = pose_errors(cameras_from_reconstruction(rec), truth)
            row = {
                "date": time.strftime("%Y-%m-%d"), "capture": str(a.workdir), "photos": len(manifest.photos), "matcher": meta["matcher"],
                "variant": name, "options": VARIANTS[name], "mapping_s": round(t_map, 1), "refine_s": round(t_refine, 1),
                "registered": errs["registered"], "median_rotation_deg_mapped": round(mapped["median_rotation_deg"], 5),
                "median_rotation_deg": round(errs["median_rotation_deg"], 5), "max_rotation_deg": round(errs["max_rotation_deg"], 5),
                "points": rec.num_points3D(),
            }
            print(json.dumps(row), flush=True)
            rows = json.loads(OUT.read_text()) if OUT.exists() else []
            OUT.write_text(json.dumps([*rows, row], indent=1))
            shutil.rmtree(run)


if __name__ == "__main__":
    main()
