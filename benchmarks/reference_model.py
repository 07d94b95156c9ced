"""An ordered capture's sfm model against a reference COLMAP model of the same frames.

    .venv/bin/python benchmarks/reference_model.py WORKDIR REFERENCE_MODEL_DIR [--jump-deg 20]

For video frames (names in capture order), where the reference is another reconstruction,
not a measured truth. Consecutive frames of a video turn by a degree or so; where one of
the two models turns by more than `--jump-deg` between consecutive frames it has put them
on different sides of the scene. Printed for each model: its jumps, with the 3D points the
two frames share in that model (frames glued across a symmetry share almost none) and what
the other model has there. Then the
estimated model is compared with the reference over each run of frames between the
reference's jumps (a similarity of the centres per run, as `ibr eval-poses` aligns):
median and largest rotation error and the median relative rotation over the run's pairs;
and every two runs aligned together (small where both models place the two runs alike).
Appends to benchmarks/results/reference_model.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.eval.poses import aligned_errors  # noqa: E402
from pipeline.geometry.camera import Camera, cameras_from_reconstruction  # noqa: E402
from pipeline.geometry.transforms import rotation_angle_deg  # noqa: E402


def poses(rec) -> dict[str, tuple[Camera, set[int]]]:
    """name -> (its camera, ids of the 3D points it observes), the registered images."""
    observed = {im.name: {p.point3D_id for p in im.points2D if p.has_point3D()} for im in rec.images.values() if im.has_pose}
    return {c.name: (c, observed[c.name]) for c in cameras_from_reconstruction(rec)}


def jumps(model: dict, names: list[str], limit_deg: float) -> list[dict]:
    """Consecutive frames the model turns by more than `limit_deg` between."""
    out = []
    for a, b in zip(names, names[1:]):
        turn = rotation_angle_deg(model[a][0].R, model[b][0].R)
        if turn > limit_deg:
            out.append({"from": a, "to": b, "turn_deg": round(turn, 1), "shared_points": len(model[a][1] & model[b][1]),
                        "points": [len(model[a][1]), len(model[b][1])]})
    return out


def compare_run(est: dict, ref: dict, run: list[str]) -> dict:
    """Rotation errors of `est` against `ref` over one run of frames, aligned by its centres
    (pipeline.eval.poses.aligned_errors, as `ibr eval-poses` aligns)."""
    _, err, rel, _ = aligned_errors([(est[n][0], ref[n][0]) for n in run])
    return {"first": run[0], "last": run[-1], "frames": len(run), "median_rotation_deg": float(np.median(err)),
            "max_rotation_deg": float(np.max(err)), "median_relative_rotation_deg": float(np.median(rel)), "errors": err, "relative": rel}


def main() -> None:
    import pycolmap

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workdir", type=Path)
    ap.add_argument("reference", type=Path)
    ap.add_argument("--jump-deg", type=float, default=20.0)
    a = ap.parse_args()

    est = poses(pycolmap.Reconstruction(str(a.workdir / "out" / "sparse" / "0")))
    ref = poses(pycolmap.Reconstruction(str(a.reference)))
    names = sorted(set(est) & set(ref))
    if len(names) < 3:
        sys.exit(f"only {len(names)} frames are in both models")
    row = {"workdir": str(a.workdir), "reference": str(a.reference), "frames": len(names),
           "estimated_only": len(set(est) - set(ref)), "reference_only": len(set(ref) - set(est)),
           "estimated_jumps": jumps(est, names, a.jump_deg), "reference_jumps": jumps(ref, names, a.jump_deg)}
    for label in ("estimated", "reference"):
        print(f"{label} model: {len(row[label + '_jumps'])} jumps over {a.jump_deg:g} deg")
        for j in row[label + "_jumps"]:
            other = est if label == "reference" else ref
            j["other_model"] = {"turn_deg": round(rotation_angle_deg(other[j["from"]][0].R, other[j["to"]][0].R), 1),
                                "shared_points": len(other[j["from"]][1] & other[j["to"]][1])}
            print(f"  {j['from']} -> {j['to']}: turns {j['turn_deg']} deg, {j['shared_points']} shared points "
                  f"(of {j['points'][0]} and {j['points'][1]}); the other model: turns {j['other_model']['turn_deg']} deg, "
                  f"{j['other_model']['shared_points']} shared points")
    cuts = [0] + [names.index(j["to"]) for j in row["reference_jumps"]] + [len(names)]
    runs = [compare_run(est, ref, names[s:e]) for s, e in zip(cuts, cuts[1:]) if e - s >= 3]
    for r in runs:
        print(f"run {r['first']}..{r['last']} ({r['frames']} frames): rotation error median {r['median_rotation_deg']:.3f} "
              f"max {r['max_rotation_deg']:.3f} deg, relative {r['median_relative_rotation_deg']:.3f} deg")
    if runs:
        row["median_rotation_deg"] = float(np.median(np.concatenate([r["errors"] for r in runs])))
        row["median_relative_rotation_deg"] = float(np.median(np.concatenate([r["relative"] for r in runs])))
        print(f"all runs: rotation error median {row['median_rotation_deg']:.3f} deg, relative {row['median_relative_rotation_deg']:.3f} deg")
    row["runs"] = [{k: v for k, v in r.items() if k not in ("errors", "relative")} for r in runs]
    # two runs aligned together: small where both models place them alike (the reference's
    # jump between them then turns one of its runs against the other, not the estimate's)
    spans = [names[s:e] for s, e in zip(cuts, cuts[1:]) if e - s >= 3]
    row["run_pairs"] = []
    for i in range(len(spans)):
        for k in range(i + 1, len(spans)):
            r = compare_run(est, ref, spans[i] + spans[k])
            row["run_pairs"].append({"runs": [i, k], "median_rotation_deg": r["median_rotation_deg"], "max_rotation_deg": r["max_rotation_deg"]})
            print(f"runs {i} and {k} aligned together: rotation error median {r['median_rotation_deg']:.3f} max {r['max_rotation_deg']:.3f} deg")
    out = Path(__file__).resolve().parent / "results" / "reference_model.json"
    doc = json.loads(out.read_text()) if out.exists() else {"rows": []}
    doc["rows"].append({**row, "when": time.strftime("%Y-%m-%d %H:%M"), "command": "benchmarks/reference_model.py " + " ".join(sys.argv[1:])})
    out.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
