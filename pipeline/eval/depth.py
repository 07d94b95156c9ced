"""Depth accuracy against ground-truth depth maps, in the true scale.

Each kept estimated pixel is lifted to 3D with its depth, moved into the true frame by
the Sim3 that aligns the estimated camera centres to the true ones (as `ibr eval-poses`),
projected into the true camera, and compared with the true z-depth there (nearest pixel).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.camera import Camera
from ..core.errors import InputError
from .poses import match_names, pose_errors
from ..geometry.transforms import Sim3


def depth_errors(cams: dict[str, Camera], depths: dict[str, np.ndarray], gt_cams: dict[str, Camera], gt_dir: Path) -> dict:
    """accuracy_1pct (share of kept pixels within 1 % relative error), completeness
    (share of all pixels kept), median_rel_error, per-view rows."""
    errs = pose_errors(list(cams.values()), gt_cams)
    sim = Sim3(errs["sim3"]["scale"], np.asarray(errs["sim3"]["R"]), np.asarray(errs["sim3"]["t"]))
    pairs = match_names(list(cams.values()), gt_cams)
    if not pairs:
        raise InputError("no estimated depth map matches a ground-truth camera by name")
    rel_all, kept, total, rows = [], 0, 0, []
    for est, gt in pairs:
        f = Path(gt_dir) / (Path(gt.name).stem + ".npy")
        if not f.is_file() or est.name not in depths:
            continue
        true = np.load(f)
        d = depths[est.name]
        H, W = d.shape
        v, u = np.mgrid[0:H, 0:W]
        has = d > 0
        total += d.size
        kept += int(has.sum())
        if not has.any():
            continue
        uv = np.stack([u[has] + 0.5, v[has] + 0.5], 1).astype(np.float64)
        pts = sim.apply(est.unproject(uv, d[has].astype(np.float64)))
        uv_t, z_t = gt.project(pts)
        ix, iy = np.floor(uv_t[:, 0]).astype(int), np.floor(uv_t[:, 1]).astype(int)
        ok = (ix >= 0) & (ix < true.shape[1]) & (iy >= 0) & (iy < true.shape[0]) & (z_t > 0)
        zt = true[iy[ok], ix[ok]]
        fin = np.isfinite(zt) & (zt > 0)
        rel = np.abs(z_t[ok][fin] - zt[fin]) / zt[fin]
        rel_all.append(rel)
        rows.append({"name": est.name, "kept": float(has.mean()), "accuracy_1pct": float(np.mean(rel < 0.01)) if len(rel) else 0.0})
    if not rel_all:
        raise InputError(f"no ground-truth depth in {gt_dir} matches the estimated views")
    rel = np.concatenate(rel_all)
    return {
        "accuracy_1pct": float(np.mean(rel < 0.01)),
        "completeness": kept / max(total, 1),
        "median_rel_error": float(np.median(rel)),
        "views": len(rows),
        "per_view": rows,
    }
