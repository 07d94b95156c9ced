"""The sfm stage's look-alike check on finished workdirs: how much nearby photos disagree.

    .venv/bin/python benchmarks/look_alike.py WORKDIR [WORKDIR ...] [--truth NAME=GT.json ...]

Each WORKDIR holds a finished `ibr run --until sfm` (any sfm version: the check is run
again on its raw model, with the photos from its ingest artifact). Prints, per workdir,
the pairs compared, the largest share of disagreeing points, the conflicting pairs and the
seconds the check took; then the side comparison of the mending (sides.py: every point
both photos see): its largest share, the photos it puts on side 1. With `--truth
WORKDIR_NAME=ground_truth_cameras.json`, for both: the largest share among pairs whose
photos the model orients consistently with the truth (both right, or both wrong by the
same turn) and the smallest and largest among the others. Appends the figures
to benchmarks/results/look_alike.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.core.cache import Cache  # noqa: E402
from pipeline.geometry.transforms import rotation_angle_deg  # noqa: E402
from pipeline.stages.sfm.look_alike import LookAlikeOptions, check_views, views_of_reconstruction  # noqa: E402
from pipeline.stages.sfm.sides import sides_of_views  # noqa: E402


def _latest(workdir: Path, stage: str) -> Path:
    """The most recently written artifact of `stage` in the workdir's cache."""
    return max(Cache(workdir).root.joinpath(stage).iterdir(), key=lambda p: p.stat().st_mtime)


def _consistent(rec, gt: dict, pairs) -> list[bool]:
    """Per pair: whether the model's relative rotation agrees with the truth's (3 deg)."""
    R = {im.name: im.cam_from_world().rotation.matrix() for im in rec.images.values() if im.has_pose}
    G = {n: np.array(c["R_world_to_cam"]) for n, c in gt.items()}
    return [rotation_angle_deg(R[p.b] @ R[p.a].T, G[p.b] @ G[p.a].T) < 3.0 for p in pairs]


def main() -> None:
    import pycolmap

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workdirs", nargs="+", type=Path)
    ap.add_argument("--truth", action="append", default=[], help="WORKDIR_NAME=ground_truth_cameras.json")
    args = ap.parse_args()
    truths = dict(t.split("=", 1) for t in args.truth)
    rows = []
    for wd in args.workdirs:
        model = _latest(wd, "sfm") / "raw_sparse" / "0"
        images = _latest(wd, "ingest") / "images"
        rec = pycolmap.Reconstruction(str(model))
        t0 = time.perf_counter()
        views = views_of_reconstruction(rec, lambda name: images / name, LookAlikeOptions())
        read_s = time.perf_counter() - t0
        check = check_views(*views)
        row = {"workdir": str(wd), **check.to_json(), "seconds": round(time.perf_counter() - t0, 2), "reading_seconds": round(read_s, 2)}
        t0 = time.perf_counter()
        sides, side_checks = sides_of_views(*views)
        row["sides"] = {"photos_on_side_1": sorted(n for n, s in sides.items() if s), "max_share": round(max((p.disagreement for p in side_checks), default=0.0), 3),
                        "seconds": round(time.perf_counter() - t0, 2)}
        if wd.name in truths:
            gt = json.loads(Path(truths[wd.name]).read_text())
            for key, pairs in (("check", check.pairs), ("sides", side_checks)):
                ok = _consistent(rec, gt, pairs)
                same = [p.disagreement for p, k in zip(pairs, ok) if k]
                cross = [p.disagreement for p, k in zip(pairs, ok) if not k]
                row[f"{key}_consistent_max"] = round(max(same, default=0.0), 3)
                row[f"{key}_inconsistent_min"] = round(min(cross, default=0.0), 3)
                row[f"{key}_inconsistent_max"] = round(max(cross, default=0.0), 3)
                row[f"{key}_inconsistent_pairs"] = len(cross)
        rows.append(row)
        print(
            f"{wd}: {row['pairs_checked']} pairs, largest disagreement {row['max_disagreement']:.3f}, "
            f"{len(row['conflicts'])} conflicting, {row['seconds']:.1f} s"
            + (f"; consistent pairs up to {row['check_consistent_max']:.3f}, "
               f"{row['check_inconsistent_pairs']} inconsistent {row['check_inconsistent_min']:.3f}-{row['check_inconsistent_max']:.3f}" if "check_consistent_max" in row else "")
        )
        print(
            f"    sides: largest share {row['sides']['max_share']:.3f}, {len(row['sides']['photos_on_side_1'])} photos on side 1, {row['sides']['seconds']:.1f} s"
            + (f"; consistent pairs up to {row['sides_consistent_max']:.3f}, "
               f"{row['sides_inconsistent_pairs']} inconsistent {row['sides_inconsistent_min']:.3f}-{row['sides_inconsistent_max']:.3f}" if "sides_consistent_max" in row else "")
        )
    out = Path(__file__).resolve().parent / "results" / "look_alike.json"
    history = json.loads(out.read_text()) if out.is_file() else []
    history.append({"date": time.strftime("%Y-%m-%d"), "runs": rows})
    out.write_text(json.dumps(history, indent=1))


if __name__ == "__main__":
    main()
