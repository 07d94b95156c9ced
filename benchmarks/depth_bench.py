"""Depth: our CPU MVS on the sample capture vs OpenCV StereoSGBM on a rectified pair.

    .venv/bin/python benchmarks/depth_bench.py --sample DIR --workdir W [--out benchmarks/results/depth.json]

W must hold a run of the sample capture through the depth stage (`ibr run DIR --workdir W
--until depth`); its timings come from out/run.json. SGBM gets the true cameras of two
neighbouring views (so its poses are perfect), is scored with the same measures against
the true depth of the left view, and timed. Also records, for ../shared/data/herzjesu_p8
when given --herzjesu-workdir, the fused point count and the median reprojection
consistency (share of kept pixels whose depth at least `min_consistent` views confirm).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.core.cache import Cache  # noqa: E402
from pipeline.eval.depth import depth_errors  # noqa: E402
from pipeline.eval.poses import load_gt_cameras  # noqa: E402
from pipeline.stages.depth import read_depth  # noqa: E402


def depth_key(wd: Path) -> str:
    """The depth stage's key in the workdir's last run that computed or used one (the
    latest run, else a method's own run.json under out/<method>/)."""
    for doc in [wd / "out" / "run.json", *sorted((wd / "out").glob("*/run.json"))]:
        for s in json.loads(doc.read_text())["stages"]:
            if s["stage"] == "depth":
                return s["key"]
    raise SystemExit(f"{wd}: no run used a depth stage (run --until depth first)")


def ours(sample: Path, wd: Path) -> dict:
    art = Cache(wd).load("depth", depth_key(wd))
    maps = read_depth(art)
    cams, depths = maps.cameras, maps.depths
    res = depth_errors(cams, depths, load_gt_cameras(sample / "ground_truth_cameras.json"), sample / "depth")
    res.pop("per_view")
    res["seconds_per_view"] = art.meta["seconds"] / max(1, len(depths))
    res["size"] = f"{next(iter(cams.values())).width}x{next(iter(cams.values())).height}"
    res["fused_points"] = json.loads(art.file("depth.json").read_text())["fused_points"]
    return res


def sgbm_pair(sample: Path, left: str = "view_010.png", right: str = "view_011.png") -> dict:
    gt = load_gt_cameras(sample / "ground_truth_cameras.json")
    L, R = gt[left], gt[right]
    imL = cv2.imread(str(sample / "images" / left))
    imR = cv2.imread(str(sample / "images" / right))
    size = (L.width, L.height)
    Rrel = R.R @ L.R.T
    Trel = (R.t - Rrel @ L.t).reshape(3, 1)
    t0 = time.perf_counter()
    R1, R2, P1, P2, Q, _, _ = cv2.stereoRectify(L.K, np.zeros(5), R.K, np.zeros(5), size, Rrel, Trel, alpha=0)
    m1 = cv2.initUndistortRectifyMap(L.K, np.zeros(5), R1, P1, size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(R.K, np.zeros(5), R2, P2, size, cv2.CV_32FC1)
    rl = cv2.remap(imL, *m1, cv2.INTER_LINEAR)
    rr = cv2.remap(imR, *m2, cv2.INTER_LINEAR)
    block = 5
    sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=96, blockSize=block, P1=8 * 3 * block**2, P2=32 * 3 * block**2,
                                 uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, disp12MaxDiff=1, mode=cv2.STEREO_SGBM_MODE_HH)
    disp = sgbm.compute(rl, rr).astype(np.float32) / 16.0
    seconds = time.perf_counter() - t0
    f = P1[0, 0]
    baseline = abs(P2[0, 3] / P2[0, 0])
    valid = disp > 0.5
    v, u = np.nonzero(valid)
    z_rect = f * baseline / disp[valid]
    rays = np.stack([u + 0.5, v + 0.5, np.ones_like(u, dtype=float)], 1) @ np.linalg.inv(P1[:, :3]).T
    X_rect = rays * z_rect[:, None]
    X_left = X_rect @ R1  # rectified -> left camera frame (R1 rotates left into rectified)
    X_world = (X_left - L.t) @ L.R
    uv, z = L.project(X_world)
    true = np.load(sample / "depth" / (Path(left).stem + ".npy"))
    ix, iy = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ok = (ix >= 0) & (ix < L.width) & (iy >= 0) & (iy < L.height) & (z > 0)
    rel = np.abs(z[ok] - true[iy[ok], ix[ok]]) / true[iy[ok], ix[ok]]
    return {
        "pair": [left, right],
        "accuracy_1pct": float(np.mean(rel < 0.01)),
        "completeness": float(ok.sum() / (L.width * L.height)),
        "median_rel_error": float(np.median(rel)),
        "seconds_per_pair": seconds,
        "size": f"{L.width}x{L.height}",
    }


def herzjesu(wd: Path) -> dict:
    art = Cache(wd).load("depth", depth_key(wd))
    info = json.loads(art.file("depth.json").read_text())
    conf = [np.load(p) for p in art.file("stereo/confidence").glob("*.npy")]
    kept = np.concatenate([c[c > 0].ravel() for c in conf]) if conf else np.zeros(0)
    return {"fused_points": info["fused_points"], "kept_share": info["kept_share"],
            "median_consistent_views": float(np.median(kept)) if len(kept) else 0.0,
            "seconds_per_view": art.meta["seconds"] / max(1, len(conf))}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sample", required=True)
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--herzjesu-workdir")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "depth.json"))
    a = ap.parse_args()
    res = {"ours_mvs": ours(Path(a.sample), Path(a.workdir)), "opencv_sgbm_pair": sgbm_pair(Path(a.sample))}
    if a.herzjesu_workdir:
        res["herzjesu_p8"] = herzjesu(Path(a.herzjesu_workdir))
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
