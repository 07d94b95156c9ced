"""Which of the depth stage's depths to trust: rules over the per-depth counts, scored
against the true depth of a synthetic capture.

    .venv/bin/python benchmarks/depth_selection.py W S [--out benchmarks/results/depth_selection.json]

W holds a run of capture S (`ibr sample S`) through the depth stage (cpu backend). For
every depth the stage kept: how many of its consistency neighbours confirm it (the
stage's count), how many see through it (the stage's count), and how many could have
tested it at all (the point lands inside the neighbour on a pixel with a depth; counted
here). Each rule keeps a subset; the table gives its share of the depths, the share of
wrong ones (over 1 % and over 5 % from the true depth) among those it keeps, and the share
of the right ones it keeps.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from benchmarks.depth_bench import depth_key  # noqa: E402
from pipeline.core.cache import Cache  # noqa: E402
from pipeline.eval.depth import pixel_errors  # noqa: E402
from pipeline.eval.poses import load_gt_cameras  # noqa: E402
from pipeline.stages.depth import read_depth  # noqa: E402
from pipeline.stages.depth.mvs import consistency_neighbours  # noqa: E402


def could_test(cams, depths, name, neighbours) -> np.ndarray:
    """(H, W) int: the neighbours in which the view's depth lands inside, in front of the
    camera, on a pixel with a depth."""
    d, ref = depths[name], cams[name]
    H, W = d.shape
    v, u = np.mgrid[0:H, 0:W]
    has = d > 0
    X = ref.unproject(np.stack([u[has] + 0.5, v[has] + 0.5], 1).astype(np.float64), d[has].astype(np.float64))
    n = np.zeros(int(has.sum()), int)
    for o in neighbours:
        ds = depths[o]
        uv, z = cams[o].project(X)
        ix, iy = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (ix >= 0) & (ix < ds.shape[1]) & (iy >= 0) & (iy < ds.shape[0]) & (z > 0)
        n[ok] += ds[iy[ok], ix[ok]] > 0
    out = np.zeros(d.shape, int)
    out[has] = n
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workdir", type=Path)
    ap.add_argument("sample", type=Path)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "depth_selection.json")
    args = ap.parse_args()
    art = Cache(args.workdir).load("depth", depth_key(args.workdir))
    maps = read_depth(art)
    if maps.consistent is None or maps.seen_through is None:
        raise SystemExit(f"{args.workdir}: the depth stage kept no counts (the colmap backend, or an older depth artifact)")
    params = art.meta.get("params", {})
    k = int(params.get("consistency_views", 10))
    cams, depths = maps.cameras, maps.depths
    errors = pixel_errors(cams, depths, load_gt_cameras(args.sample / "ground_truth_cameras.json"), args.sample / "depth")
    C, T, V, E = [], [], [], []
    neighbours = consistency_neighbours(cams, k)  # those the depth stage checked each view against
    for n in sorted(errors):
        has = depths[n] > 0
        nb = neighbours[n]
        C.append(maps.consistent[n][has].astype(int))
        T.append(maps.seen_through[n][has].astype(int))
        V.append(could_test(cams, depths, n, nb)[has])
        E.append(errors[n][has])
    C, T, V, E = (np.concatenate(x) for x in (C, T, V, E))
    scored = np.isfinite(E)
    C, T, V, E = C[scored], T[scored], V[scored], E[scored]
    right = E < 0.01
    rules = {
        "every kept depth (the stage's own filter)": np.ones_like(right),
        "3 confirm": C >= 3,
        "4 confirm": C >= 4,
        "5 confirm": C >= 5,
        "none sees through": T == 0,
        "at most 1 sees through": T <= 1,
        "half of those that could test it confirm": C >= np.ceil(0.5 * V),
        "60 % of those that could test it confirm": C >= np.ceil(0.6 * V),
        "3 confirm, none sees through": (C >= 3) & (T == 0),
        "4 confirm, none sees through (the LDI's default)": (C >= 4) & (T == 0),
    }
    rows = []
    print(f"{len(E)} scored depths, {np.mean(~right):.2%} off by over 1 %, {np.mean(E > 0.05):.2%} over 5 %")
    for label, keep in rules.items():
        row = {"rule": label, "kept": float(keep.mean()), "off_1pct": float(np.mean(~right[keep])),
               "off_5pct": float(np.mean(E[keep] > 0.05)), "right_kept": float(np.sum(keep & right) / max(right.sum(), 1))}
        rows.append(row)
        print(f"| {label} | {row['kept']:.1%} | {row['off_1pct']:.2%} | {row['off_5pct']:.2%} | {row['right_kept']:.1%} |")
    args.out.write_text(json.dumps({"workdir": str(args.workdir), "sample": str(args.sample), "depths": int(len(E)), "rules": rows}, indent=1))


if __name__ == "__main__":
    main()
