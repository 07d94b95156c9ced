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


def _alignment(cams: dict[str, Camera], gt_cams: dict[str, Camera]) -> Sim3:
    errs = pose_errors(list(cams.values()), gt_cams)
    return Sim3(errs["sim3"]["scale"], np.asarray(errs["sim3"]["R"]), np.asarray(errs["sim3"]["t"]))


def relative_errors(est: Camera, depth: np.ndarray, gt: Camera, true: np.ndarray, sim: Sim3) -> np.ndarray:
    """(H, W) relative error |z - z_true| / z_true of each kept pixel of `depth` (est's
    z-depth, 0 = none), its point moved by `sim` into the true frame and compared with
    `true` (gt's z-depth map) at the nearest pixel; NaN where there is no depth or the point
    has no true depth (outside the true view, behind it, or a hole in `true`)."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W]
    has = depth > 0
    out = np.full(depth.shape, np.nan)
    if not has.any():
        return out
    uv = np.stack([u[has] + 0.5, v[has] + 0.5], 1).astype(np.float64)
    pts = sim.apply(est.unproject(uv, depth[has].astype(np.float64)))
    uv_t, z_t = gt.project(pts)
    ix, iy = np.floor(uv_t[:, 0]).astype(int), np.floor(uv_t[:, 1]).astype(int)
    ok = (ix >= 0) & (ix < true.shape[1]) & (iy >= 0) & (iy < true.shape[0]) & (z_t > 0)
    zt = np.full(len(z_t), np.nan)
    zt[ok] = true[iy[ok], ix[ok]]
    fin = np.isfinite(zt) & (zt > 0)
    rel = np.full(len(z_t), np.nan)
    rel[fin] = np.abs(z_t[fin] - zt[fin]) / zt[fin]
    out[has] = rel
    return out


def pixel_errors(cams: dict[str, Camera], depths: dict[str, np.ndarray], gt_cams: dict[str, Camera], gt_dir: Path) -> dict[str, np.ndarray]:
    """Per estimated view with a true depth map (<gt_dir>/<stem>.npy): relative_errors."""
    sim = _alignment(cams, gt_cams)
    pairs = match_names(list(cams.values()), gt_cams)
    if not pairs:
        raise InputError("no estimated depth map matches a ground-truth camera by name")
    out = {}
    for est, gt in pairs:
        f = Path(gt_dir) / (Path(gt.name).stem + ".npy")
        if f.is_file() and est.name in depths:
            out[est.name] = relative_errors(est, depths[est.name], gt, np.load(f), sim)
    if not out:
        raise InputError(f"no ground-truth depth in {gt_dir} matches the estimated views")
    return out


def depth_errors(cams: dict[str, Camera], depths: dict[str, np.ndarray], gt_cams: dict[str, Camera], gt_dir: Path) -> dict:
    """accuracy_1pct (share of kept pixels within 1 % relative error), completeness
    (share of all pixels kept), median_rel_error, per-view rows."""
    errors = pixel_errors(cams, depths, gt_cams, gt_dir)
    rel_all, kept, total, rows = [], 0, 0, []
    for name, err in errors.items():
        d = depths[name]
        total += d.size
        kept += int(np.count_nonzero(d > 0))
        if not np.any(d > 0):
            continue
        rel = err[np.isfinite(err)]
        rel_all.append(rel)
        rows.append({"name": name, "kept": float(np.mean(d > 0)), "accuracy_1pct": float(np.mean(rel < 0.01)) if len(rel) else 0.0})
    if not rel_all:
        raise InputError("no estimated depth map keeps a pixel that a true depth map can score")
    rel = np.concatenate(rel_all)
    return {
        "accuracy_1pct": float(np.mean(rel < 0.01)),
        "completeness": kept / max(total, 1),
        "median_rel_error": float(np.median(rel)),
        "views": len(rows),
        "per_view": rows,
    }
