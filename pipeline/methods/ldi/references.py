"""Which training views become the LDI's reference cameras.

`spread`: farthest-point sampling of the camera centres (view_selection.spread_cameras).

`path`: the views that best cover what the fly-through shows. Each candidate's depth
samples are projected into a subsample of the path's frames on a coarse grid of cells; a
candidate covers a cell where its nearest sample there lies on the front-most surface any
candidate puts in that cell (within `tolerance`, relative), and covers it with a quality
in [0, 1]: how closely its ray to the point follows the frame's (cos^ANGLE_POWER of the
angle between them, falling off like an unstructured-lumigraph weight) times how densely
it samples the point for the frame (1 when its pixel footprint there is no larger than
the frame's, else the ratio). References are then picked greedily to maximise the summed
best quality over all cells (facility location: submodular, so the greedy choice is
within 1 - 1/e of the best), so each new reference goes where the path sees what the
chosen ones cover poorly or not at all; then one chosen view is swapped for one left out
while a swap raises the sum (the greedy order can take the lesser of two neighbouring
views, and which one becomes a reference moves a nearby view's render by decibels).
"""

from __future__ import annotations

import numpy as np

from ...geometry.camera import Camera
from ...geometry.view_selection import spread_cameras

ANGLE_POWER = 8  # cos^8: 0.89 at 10 deg, 0.61 at 20, 0.32 at 30
PATH_FRAMES = 32  # frames of the path the coverage is measured in
GRID_CELLS = 64  # cells along the longest side of a frame
SAMPLES_PER_VIEW = 8000  # depth samples of each candidate projected


def view_samples(cam: Camera, depth: np.ndarray, count: int = SAMPLES_PER_VIEW) -> np.ndarray:
    """(N, 3) world points of an even subset of at most `count` of the valid pixels of a
    depth map (H, W) (z, 0 = none) of `cam`."""
    i, j = np.nonzero(depth > 0)
    if len(i) > count:
        pick = np.linspace(0, len(i) - 1, count).astype(int)
        i, j = i[pick], j[pick]
    uv = np.stack([j + 0.5, i + 0.5], axis=1)
    return cam.unproject(uv, depth[i, j].astype(np.float64))


def coverage_quality(cams: list[Camera], samples: list[np.ndarray], frames: list[Camera], tolerance: float = 0.05,
                     cells: int = GRID_CELLS) -> np.ndarray:
    """(C, M) quality with which candidate c covers each of the M cells of all frames
    (0 = not at all); cams (C) with samples (C) world points (N_c, 3), frames the target
    cameras."""
    blocks = []
    for f in frames:
        s = min(1.0, cells / max(f.width, f.height))
        gw, gh = max(1, int(round(f.width * s))), max(1, int(round(f.height * s)))
        z_near = np.full((len(cams), gw * gh), np.inf)
        quality = np.zeros((len(cams), gw * gh))
        f_focal = float(np.sqrt(abs(np.linalg.det(f.K[:2, :2]))))
        for c, (cam, pts) in enumerate(zip(cams, samples)):
            if len(pts) == 0:
                continue
            uv, z = f.project(pts)
            inside = f.in_frame(uv, z)
            if not inside.any():
                continue
            p, uv, z = pts[inside], uv[inside], z[inside]
            cell = np.minimum((uv[:, 1] * s).astype(int), gh - 1) * gw + np.minimum((uv[:, 0] * s).astype(int), gw - 1)
            to_f, to_c = p - f.center, p - cam.center
            d_f, d_c = np.linalg.norm(to_f, axis=1), np.linalg.norm(to_c, axis=1)
            cos = np.clip(np.sum(to_f * to_c, axis=1) / (d_f * d_c + 1e-12), 0.0, 1.0)
            c_focal = float(np.sqrt(abs(np.linalg.det(cam.K[:2, :2]))))
            density = np.minimum(1.0, (d_f / f_focal) / (d_c / c_focal + 1e-12))
            q = cos**ANGLE_POWER * density
            order = np.lexsort((z, cell))  # by cell, nearest first
            first = np.r_[True, cell[order][1:] != cell[order][:-1]]
            nearest = order[first]
            z_near[c, cell[nearest]] = z[nearest]
            quality[c, cell[nearest]] = q[nearest]
        front = z_near.min(axis=0)
        on_front = z_near <= front * (1.0 + tolerance)
        blocks.append(np.where(on_front, quality, 0.0))
    return np.concatenate(blocks, axis=1) if blocks else np.zeros((len(cams), 0))


def facility_location(quality: np.ndarray, k: int) -> list[int]:
    """Greedy choice of min(k, C) rows of quality (C, M) maximising the sum over columns of
    the best chosen row's value, in the order chosen; fewer where the rows left add
    nothing."""
    best = np.zeros(quality.shape[1])
    chosen: list[int] = []
    left = list(range(quality.shape[0]))
    while left and len(chosen) < k:
        gains = np.array([np.maximum(quality[c] - best, 0.0).sum() for c in left])
        i = int(np.argmax(gains))
        if gains[i] <= 0:
            break
        chosen.append(left.pop(i))
        best = np.maximum(best, quality[chosen[-1]])
    return chosen


def coverage(quality: np.ndarray, rows: list[int]) -> float:
    """The facility-location objective: the sum over the columns of quality (C, M) of the
    best value among `rows`."""
    return float(quality[rows].max(axis=0).sum()) if rows else 0.0


def improve_by_swaps(quality: np.ndarray, chosen: list[int], max_rounds: int = 32) -> list[int]:
    """`chosen` rows of quality (C, M) after swaps of one chosen row for one left out, the
    best swap each round while one raises the objective (`coverage`) by more than 1e-9 of
    it. The greedy choice is within 1 - 1/e of the best but can miss it by a hair that
    decides between two neighbouring views; a swap finds such a set."""
    chosen = list(chosen)
    left = [c for c in range(quality.shape[0]) if c not in chosen]
    if len(chosen) < 2 or not left:
        return chosen
    value = coverage(quality, chosen)
    for _ in range(max_rounds):
        best_gain, best_swap = 1e-9 * value, None
        for i in range(len(chosen)):
            without = quality[chosen[:i] + chosen[i + 1:]].max(axis=0)  # (M,)
            values = np.maximum(without[None], quality[left]).sum(axis=1)  # (L,)
            j = int(np.argmax(values))
            if values[j] - value > best_gain:
                best_gain, best_swap = values[j] - value, (i, j)
        if best_swap is None:
            break
        i, j = best_swap
        chosen[i], left[j] = left[j], chosen[i]
        value += best_gain
    return chosen


def choose_references(cams: list[Camera], depths: list[np.ndarray], k: int, how: str, path: list[Camera] | None = None) -> list[int]:
    """Indices (sorted) of min(k, C) of the cameras to hold reference LDIs: `how` = "spread"
    over the capture, or "path": those that best cover the frames of `path` (see the module
    docstring), completed by spreading where the path asks for fewer than k."""
    if k >= len(cams):
        return list(range(len(cams)))  # every camera: nothing to choose, no coverage to measure
    chosen: list[int] = []
    if how == "path" and path:
        frames = [path[i] for i in np.linspace(0, len(path) - 1, min(PATH_FRAMES, len(path))).round().astype(int)]
        quality = coverage_quality(cams, [view_samples(c, d) for c, d in zip(cams, depths)], frames)
        chosen = improve_by_swaps(quality, facility_location(quality, k))
    for i in spread_cameras(cams, len(cams)):
        if len(chosen) >= k:
            break
        if i not in chosen:
            chosen.append(i)
    return sorted(chosen)
