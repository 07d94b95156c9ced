"""Camera pose accuracy against ground truth after a Sim3 alignment of the centres."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..geometry.camera import Camera
from ..core.errors import InputError
from ..geometry.transforms import rotation_angle_deg, umeyama


def load_gt_cameras(path: Path) -> dict[str, Camera]:
    """A ground_truth_cameras.json (see shared/data/README.md) -> {name: Camera}."""
    try:
        doc = json.loads(Path(path).read_text())
        return {name: Camera.from_json(d, name) for name, d in doc.items()}
    except (OSError, json.JSONDecodeError, KeyError, ValueError) as e:
        raise InputError(f"ground-truth cameras {path}: {e}") from None


def match_names(estimated: list[Camera], truth: dict[str, Camera]) -> list[tuple[Camera, Camera]]:
    """Pair estimated and true cameras by name, ignoring extensions (x.png matches x.jpg)."""
    by_stem = {Path(n).stem: c for n, c in truth.items()}
    pairs = []
    for c in estimated:
        t = truth.get(c.name) or by_stem.get(Path(c.name).stem)
        if t is not None:
            pairs.append((c, t))
    return pairs


def pose_errors(estimated: list[Camera], truth: dict[str, Camera]) -> dict:
    """Sim3-align the estimated centres to the true ones; rotation and centre errors.

    Centre errors are in the ground truth's units; `_rel` divides by the extent of the
    true camera centres (their largest pairwise distance). `median_relative_rotation_deg`
    needs no alignment: the median over camera pairs (i, j) of the angle between the
    estimated and the true R_i R_j^T. When the true centres span little in some direction
    (a row of cameras at one height), the centre alignment's rotation about the long axis is
    poorly determined and can dominate the aligned rotation errors; this one shows it.
    """
    pairs = match_names(estimated, truth)
    if len(pairs) < 3:
        raise InputError(f"only {len(pairs)} estimated cameras match ground-truth names; need 3")
    sim, rot_err, relative, center_err = aligned_errors(pairs)
    all_gt = np.array([t.center for t in truth.values()])
    extent = float(np.max(np.linalg.norm(all_gt[:, None] - all_gt[None], axis=-1)))
    return {
        "registered": len(pairs),
        "total": len(truth),
        "median_rotation_deg": float(np.median(rot_err)),
        "max_rotation_deg": float(np.max(rot_err)),
        "median_relative_rotation_deg": float(np.median(relative)),
        "median_center_error": float(np.median(center_err)),
        "median_center_error_rel": float(np.median(center_err) / extent) if extent > 0 else float("nan"),
        "scene_extent": extent,
        "sim3": {"scale": sim.scale, "R": sim.R.tolist(), "t": sim.t.tolist()},
    }


def aligned_errors(pairs: list[tuple[Camera, Camera]]):
    """For (estimated, true) camera pairs (at least 3): the Sim3 taking the estimated centres
    onto the true ones, the rotation error of each pair after it (N,) in degrees, the
    relative rotation error of every two pairs (N (N - 1) / 2,) in degrees (no alignment),
    and each centre's distance from its true one after it (N,) in the truth's units."""
    est_c = np.array([e.center for e, _ in pairs])
    gt_c = np.array([t.center for _, t in pairs])
    sim = umeyama(est_c, gt_c)
    center_err = np.linalg.norm(sim.apply(est_c) - gt_c, axis=1)
    rot_err = np.array([rotation_angle_deg(t.R, e.R @ sim.R.T) for e, t in pairs])
    relative = np.array([
        rotation_angle_deg(pairs[i][0].R @ pairs[j][0].R.T, pairs[i][1].R @ pairs[j][1].R.T)
        for i in range(len(pairs))
        for j in range(i + 1, len(pairs))
    ])
    return sim, rot_err, relative, center_err
