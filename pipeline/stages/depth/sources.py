"""Which views each reference view's plane sweep takes as sources: those that see its SfM
points at a useful triangulation angle, chosen one at a time for the points the chosen
ones leave short (the sweep scores a pixel by its few best sources,
SweepOptions.scored_sources)."""

from __future__ import annotations

import numpy as np

from ...geometry.camera import Camera


def select_sources(xyz: np.ndarray, vis: dict[str, np.ndarray], names: list[str], cams: dict[str, Camera],
                   num_sources: int, min_triangulation_deg: float, need: int) -> dict[str, list[str]]:
    """Per reference view, up to num_sources views (greedy_sources, each point wanted in
    `need` of them) among those that see at least 10 of its SfM points at a median
    triangulation angle of at least min_triangulation_deg, each weighted by
    min(angle / 5 deg, 1). xyz (N, 3) the SfM points, vis: image name -> indices into xyz
    of the points it observes (SfmScene's `points` and `visibility`)."""
    from scipy.sparse import csr_matrix

    ids = [vis.get(n, np.zeros(0, int)) for n in names]
    # (points, views) who sees what, so that one row slice gives every view's share of a
    # reference's points at once instead of a set intersection per pair of views
    points = np.concatenate(ids) if ids else np.zeros(0, int)
    views = np.repeat(np.arange(len(names)), [len(v) for v in ids])
    sees_point = csr_matrix((np.ones(len(points), np.int8), (points, views)), shape=(len(xyz), len(names)))
    centers = np.array([cams[n].center for n in names], np.float64).reshape(-1, 3)
    out = {}
    for i, ref in enumerate(names):
        pts = ids[i]
        sees = sees_point[pts].toarray().T > 0  # (views, points of ref)
        sees[i] = False
        others = np.flatnonzero(sees.sum(1) >= 10)
        cos = ray_cosines(xyz[pts] - centers[i], centers[others] - centers[i])
        median = median_angle(cos, sees[others])
        wide = median >= min_triangulation_deg
        others = others[wide]
        weights = np.minimum(median[wide] / 5.0, 1.0)
        chosen = greedy_sources(sees[others], weights, num_sources, min(need, num_sources))
        out[ref] = [names[others[c]] for c in chosen]
    return out


def median_angle(cos: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(R, N) cosines, (R, N) bool mask with at least one True per row -> (R,) median
    angle in degrees of each row's masked cosines."""
    # the angle falls as the cosine grows: sort the cosines, and take arccos of the middle
    # two only
    ordered = np.sort(np.where(mask, -cos, np.inf), axis=1)
    count = mask.sum(1)
    rows = np.arange(len(cos))
    low, high = -ordered[rows, (count - 1) // 2], -ordered[rows, count // 2]
    return (np.degrees(np.arccos(low)) + np.degrees(np.arccos(high))) / 2


def ray_cosines(points: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(P, 3) points and (O, 3) camera centres, both relative to a reference camera's
    centre -> (O, P) cosines, in [-1, 1], of the angle between the reference's ray to
    each point and each camera's."""
    # from (O, 3) x (3, P) products, not an (O, P, 3) array of rays: |x - c|^2 = |x|^2 -
    # 2 c.x + |c|^2 and (x - c).x/|x| = |x| - c.x/|x|
    dist = np.linalg.norm(points, axis=1)  # (P,)
    along = centers @ points.T  # (O, P): c . x
    other_dist = np.sqrt(np.maximum(dist**2 - 2 * along + np.sum(centers**2, 1)[:, None], 0))
    return np.clip((dist - along / np.maximum(dist, 1e-12)) / np.maximum(other_dist, 1e-12), -1, 1)


def greedy_sources(sees: np.ndarray, weights: np.ndarray, k: int, need: int) -> list[int]:
    """Up to k indices of candidate views, given sees (C, P) bool (which of the reference's
    P SfM points each candidate sees) and weights (C,), one at a time: each next the
    candidate whose points' shortfall (`need` less the chosen views that see the point, at
    least 0), summed and times its weight, is largest (ties: all its points times its
    weight, then the earlier candidate)."""
    # the sweep scores a pixel by its few best sources: a point fewer of them see (near
    # the reference's frame edge, where the far views look past it) gets no depth, so a
    # view that sees such points beats one that adds to the points already seen, the more
    # so the fewer see them
    seen_by = np.zeros(sees.shape[1], np.int64)  # per point, the chosen views that see it
    every_point = weights * sees.sum(1)
    left = np.ones(len(sees), bool)
    chosen: list[int] = []
    while left.any() and len(chosen) < k:
        gain = weights * (sees @ np.maximum(need - seen_by, 0))
        # lexsort's last key is the primary one; the index breaks the remaining ties
        order = np.lexsort((np.arange(len(sees)), -every_point, -gain))
        best = int(order[left[order]][0])
        chosen.append(best)
        left[best] = False
        seen_by += sees[best]
    return chosen
