"""The final robust adjustment's linear solver against the points' track lengths (issue 17).

    .venv/bin/python benchmarks/sfm_solver.py MODEL [MODEL ...] [--solvers direct,iterative]

MODEL: a COLMAP model folder, e.g. a finished workdir's cache/sfm/<key>/raw_sparse/0 (the
model the sfm stage refined). A plain least-squares adjustment first takes it back to what
the mapper hands over; then, from that same start, the stage's robust adjustment (Cauchy
loss, pipeline/stages/sfm/refine.py) runs with each linear solver: "direct" is pycolmap's
choice by photo count (DENSE_SCHUR up to 50 photos, SPARSE_SCHUR up to 1000), "iterative"
ITERATIVE_SCHUR with a Schur-Jacobi preconditioner. Per model and solver: the observed track
length (refine.observed_track_length), seconds, Ceres' linear-solver seconds, iterations,
final cost, and the largest rotation between the solvers' results. Results are appended to
benchmarks/results/sfm_solver.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
OUT = ROOT / "benchmarks" / "results" / "sfm_solver.json"


def adjust(rec, ba) -> dict:
    """Adjust every posed image of `rec` in place under `ba`, two cameras' poses fixing the
    gauge; Ceres' figures."""
    import pycolmap

    from pipeline.stages.sfm.refine import whole_model_config

    config = whole_model_config(rec)
    t0 = time.perf_counter()
    summary = pycolmap.create_default_ceres_bundle_adjuster(ba, config, rec).solve().ceres_summary
    return {"seconds": round(time.perf_counter() - t0, 1), "linear_solver_s": round(summary.linear_solver_time_in_seconds, 1),
            "linear_solver": str(summary.linear_solver_type_used).split(".")[-1], "iterations": summary.num_successful_steps + summary.num_unsuccessful_steps,
            "final_cost": summary.final_cost}


def max_rotation_deg(a, b) -> float:
    """The largest angle between the two models' orientations of one image, in degrees."""
    from pipeline.geometry.transforms import rotation_angle_deg

    return max(rotation_angle_deg(image.cam_from_world().rotation.matrix(), b.images[image_id].cam_from_world().rotation.matrix())
               for image_id, image in a.images.items())


def main() -> None:
    import pycolmap

    from pipeline.io import glog
    from pipeline.stages.sfm.refine import RefineOptions, ba_options, observed_track_length

    ap = argparse.ArgumentParser()
    ap.add_argument("models", type=Path, nargs="+")
    ap.add_argument("--solvers", default="direct,iterative")
    a = ap.parse_args()
    glog.quiet()
    rows = []
    for model in a.models:
        start = pycolmap.Reconstruction(str(model))
        plain = ba_options(RefineOptions(loss="trivial"), refine_pp=False)
        adjust(start, plain)
        results = {}
        for solver in a.solvers.split(","):
            rec = pycolmap.Reconstruction(start)
            figures = adjust(rec, ba_options(RefineOptions(), refine_pp=False, iterative=solver == "iterative"))
            results[solver] = rec
            row = {"date": time.strftime("%Y-%m-%d"), "model": str(model), "photos": rec.num_reg_images(),
                   "observations": int(sum(p.track.length() for p in rec.points3D.values())),
                   "observed_track_length": round(observed_track_length(rec), 1), "solver": solver, **figures}
            first = next(iter(results.values()))
            row["max_rotation_from_first_deg"] = max_rotation_deg(first, rec)
            print(json.dumps(row), flush=True)
            rows.append(row)
    old = json.loads(OUT.read_text()) if OUT.exists() else []
    OUT.write_text(json.dumps([*old, *rows], indent=1))


if __name__ == "__main__":
    main()
