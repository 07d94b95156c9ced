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
    # each global refinement one adjustment instead of up to 5 (retriangulating between them)
    "global_refinements_1": {"ba_global_max_refinements": 1},
    "global_refinements_2": {"ba_global_max_refinements": 2},
}


def main():
    from benchmarks._sfm_database import matched_capture, parse_arguments, stage_refine_options
    from pipeline.eval.poses import load_gt_cameras, pose_errors
    from pipeline.geometry.camera import cameras_from_reconstruction
    from pipeline.io.colmap import set_option
    from pipeline.stages.sfm.mapping import incremental_options, map_database
    from pipeline.stages.sfm.refine import refine

    a = parse_arguments(VARIANTS)
    truth = load_gt_cameras(a.truth)
    with tempfile.TemporaryDirectory() as tmp:
        c = matched_capture(a.workdir, a.db, Path(tmp))
        for name in a.variants.split(","):
            run = Path(tmp) / name
            run.mkdir()
            shutil.copy(c.db, run / "database.db")
            opts = incremental_options(c.params, c.fixed_camera)
            for path, value in VARIANTS[name].items():
                set_option(opts, path, value)
            t0 = time.perf_counter()
            rec = map_database(c.ctx, run / "database.db", c.manifest.images_dir, run / "mapping", c.fixed_camera, len(c.manifest.photos), options=opts)
            t_map = time.perf_counter() - t0
            mapped = pose_errors(cameras_from_reconstruction(rec), truth)
            t0 = time.perf_counter()
            rec = refine(rec, stage_refine_options(c))
            t_refine = time.perf_counter() - t0
            errs = pose_errors(cameras_from_reconstruction(rec), truth)
            row = {
                "date": time.strftime("%Y-%m-%d"), "capture": str(a.workdir), "photos": len(c.manifest.photos), "matcher": c.matcher,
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
