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


def main():
    import pycolmap

    from benchmarks._sfm_database import matched_capture, parse_arguments, stage_refine_options
    from pipeline.eval.poses import load_gt_cameras, pose_errors
    from pipeline.geometry.camera import cameras_from_reconstruction
    from pipeline.stages.sfm.mapping import map_database
    from pipeline.stages.sfm.refine import refine

    a = parse_arguments(VARIANTS)
    truth = load_gt_cameras(a.truth)
    with tempfile.TemporaryDirectory() as tmp:
        c = matched_capture(a.workdir, a.db, Path(tmp))
        run = Path(tmp) / "map"
        run.mkdir()
        shutil.copy(c.db, run / "database.db")
        t0 = time.perf_counter()
        mapped = map_database(c.ctx, run / "database.db", c.manifest.images_dir, run / "mapping", c.fixed_camera, len(c.manifest.photos))
        print(f"mapping: {time.perf_counter() - t0:.0f} s, {mapped.num_reg_images()} registered", flush=True)
        for name in a.variants.split(","):
            outcome = {}
            t0 = time.perf_counter()
            rec = refine(pycolmap.Reconstruction(mapped), stage_refine_options(c, VARIANTS[name]), outcome=outcome)
            t_refine = time.perf_counter() - t0
            errs = pose_errors(cameras_from_reconstruction(rec), truth)
            row = {
                "date": time.strftime("%Y-%m-%d"), "capture": str(a.workdir), "photos": len(c.manifest.photos), "matcher": c.matcher,
                "variant": name, "options": VARIANTS[name], "refine_s": round(t_refine, 1), "steps_s": outcome.get("seconds"),
                "registered": errs["registered"], "median_rotation_deg": round(errs["median_rotation_deg"], 5),
                "max_rotation_deg": round(errs["max_rotation_deg"], 5), "principal_point": outcome.get("principal_point"),
                "principal_point_sigma": outcome.get("principal_point_sigma"),
            }
            print(json.dumps(row), flush=True)
            rows = json.loads(OUT.read_text()) if OUT.exists() else []
            OUT.write_text(json.dumps([*rows, row], indent=1))


if __name__ == "__main__":
    main()
