"""How many verified image pairs of a synthetic capture match across a symmetry (issue 16).

    .venv/bin/python benchmarks/symmetric_pairs.py CAPTURE [--work DIR]

CAPTURE is a synthetic capture with true cameras (`ibr sample OUT --scene object`: a box
whose opposite faces carry the same print). Its photos are matched exhaustively with the
sfm stage's feature options (affine-adapted DSP-SIFT), and each verified pair's inlier
matches are checked against the true epipolar geometry: a pair whose median Sampson
distance is over 3 px is wrong, matched across the symmetry. Prints how many pairs are
wrong, their inlier counts beside the right ones', and how many photos have a wrong pair
as their strongest (most inliers); appends the figures to
benchmarks/results/symmetric_pairs.json.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
WRONG_PX = 3.0


def main() -> None:
    import pycolmap

    from pipeline.eval.poses import load_gt_cameras
    from pipeline.geometry.epipolar import fundamental_matrix, sampson_distance
    from pipeline.io.glog import info_dropped

    ap = argparse.ArgumentParser()
    ap.add_argument("capture", type=Path)
    ap.add_argument("--work", type=Path, default=None, help="keep the database here (default: a temporary folder)")
    a = ap.parse_args()
    gt = load_gt_cameras(a.capture / "ground_truth_cameras.json")
    with tempfile.TemporaryDirectory() as tmp:
        work = a.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        db = work / "database.db"
        if not db.exists():
            ext = pycolmap.FeatureExtractionOptions()
            ext.sift.estimate_affine_shape = True
            ext.sift.domain_size_pooling = True
            with info_dropped():
                pycolmap.extract_features(db, a.capture / "images", camera_mode=pycolmap.CameraMode.SINGLE, extraction_options=ext)
                pycolmap.match_exhaustive(db)
        d = pycolmap.Database.open(str(db))
        names = {im.image_id: im.name for im in d.read_all_images()}
        keypoints = {i: d.read_keypoints(i)[:, :2] for i in names}
        pair_ids, geometries = d.read_two_view_geometries()
        d.close()
    pairs = []
    for pid, g in zip(pair_ids, geometries):
        m = g.inlier_matches
        if len(m) == 0:
            continue
        i, j = pycolmap.pair_id_to_image_pair(int(pid))
        ca, cb = gt[names[i]], gt[names[j]]
        err = sampson_distance(fundamental_matrix(ca.K, ca.R, ca.t, cb.K, cb.R, cb.t), keypoints[i][m[:, 0]], keypoints[j][m[:, 1]])
        pairs.append({"a": names[i], "b": names[j], "inliers": int(len(m)), "median_sampson_px": float(np.median(err))})
    wrong = [p for p in pairs if p["median_sampson_px"] > WRONG_PX]
    right = [p for p in pairs if p["median_sampson_px"] <= WRONG_PX]
    strongest = {}  # photo -> its pair with the most inliers
    for p in pairs:
        for name in (p["a"], p["b"]):
            if name not in strongest or p["inliers"] > strongest[name]["inliers"]:
                strongest[name] = p
    row = {
        "capture": str(a.capture), "photos": len(names), "verified_pairs": len(pairs), "wrong_pairs": len(wrong),
        "wrong_inliers_median": float(np.median([p["inliers"] for p in wrong])) if wrong else None,
        "wrong_inliers_max": max((p["inliers"] for p in wrong), default=None),
        "right_inliers_median": float(np.median([p["inliers"] for p in right])) if right else None,
        "photos_whose_strongest_pair_is_wrong": sum(1 for p in strongest.values() if p["median_sampson_px"] > WRONG_PX),
        "when": time.strftime("%Y-%m-%d %H:%M"),
    }
    print(json.dumps(row, indent=1))
    out = ROOT / "benchmarks" / "results" / "symmetric_pairs.json"
    doc = json.loads(out.read_text()) if out.exists() else {"rows": []}
    doc["rows"].append(row)
    out.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
