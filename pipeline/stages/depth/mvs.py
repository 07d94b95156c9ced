"""Plane-sweep multi-view stereo on the CPU (OpenCV and numba), with geometric-consistency filtering.

For a reference view: fronto-parallel planes at `num_depths` depths uniform in inverse
depth over the range of the SfM points it sees; each source image is warped onto every
plane (a homography, cv2.warpPerspective), compared with the reference by zero-mean NCC
in a square window (box filters), and the per-source costs 1 - NCC are aggregated as the
mean of the `scored_sources` best (robust to the sources that do not see the point). The
winner is refined to sub-hypothesis precision by a parabola through its neighbours in
inverse depth. Pixels with weak texture (window standard deviation below
`min_texture_std`) or a poor match (NCC below `min_ncc`) get no depth. `geometric_filter`
then keeps only depths that `min_consistent` other views agree with (reprojection error in
pixels and relative depth error), and counts for each kept depth the views that see
through it (a surface beyond the point along their ray to it).

Coarse to fine (`levels` > 0): the sweep of every plane runs only at the coarsest level
(half the resolution and half the hypotheses per level); a finer level searches
2 `refine_radius` + 1 hypotheses around the coarser answer with every pixel at its own
inverse depth (the source sampled per pixel, `_sweep_kernels.warp_at_inverse_depths`),
then again around the good matches near each poor one (`reseed_windows`), keeping per
pixel the best minimum that lies inside its search.

A square window straddling a foreground's outline matches at the foreground's depth, which
widens the foreground onto the background beside it by up to half a window. With
`edges`, the pixels whose window holds a depth edge then choose again between their own
depth and the window's nearest and farthest, each scored with the window weighted by colour
likeness to its centre (adaptive support weights, Yoon and Kweon 2006; `refine_depth_edges`).

The sweep keeps a running minimum over the hypotheses (and the costs either side of it for
the parabola), so its memory is a few images, not one cost volume; the hypotheses are
scored a few at a time on a thread pool (OpenCV and the numba kernels release the GIL).

Shapes: images (H, W) float32 gray in [0, 1]; depth (H, W) float32 z-depth, 0 = none.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ...geometry.camera import Camera
from ._sweep_kernels import mean_of_smallest_stack, ncc_cost, warp_at_inverse_depths, weighted_ncc_cost


@dataclass(frozen=True)
class SweepOptions:
    num_depths: int = 160
    """hypotheses at the finest level, uniform in inverse depth"""
    window: int = 7
    """NCC window side in pixels (odd)"""
    min_ncc: float = 0.5
    """lowest NCC kept (also what counts as a good match for the reseeding)"""
    min_texture_std: float = 0.015
    """windows with less intensity spread (0..1) get no depth"""
    levels: int = 0
    """coarser levels: each sweeps half the hypotheses at half the resolution, and the
    finer level searches only around the coarser answer (0 = one sweep of every plane)"""
    refine_radius: int = 3
    """hypotheses searched either side of a starting inverse depth at a finer level"""
    reseed_windows: tuple[int, ...] = (15, 47, 143)
    """at a finer level, the sides in pixels of the neighbourhoods whose good matches
    start another search (where the coarse level matched wrongly, a blob of poor matches
    amid good ones, its surroundings usually have the answer)"""
    edges: bool = False
    """re-decide the pixels whose window holds a depth edge (refine_depth_edges)"""
    scored_sources: int = 2
    """a pixel's cost at a hypothesis is the mean of its this many lowest per-source costs
    (all of them where there are fewer sources): a source that does not see the point
    (occluded, outside its frame) scores it badly and is left out"""

    def scored(self, sources: int) -> int:
        """How many of `sources` per-source costs a pixel's cost averages."""
        return max(1, min(self.scored_sources, sources))

    def hypotheses(self, height: int, width: int) -> int:
        """How many hypotheses a sweep of an image this size scores (its progress units)."""
        c = self.coarse(height, width)
        if c is None:
            return self.num_depths
        return c[0].hypotheses(c[1], c[2]) + (1 + len(self.reseed_windows)) * (2 * self.refine_radius + 1)

    def coarse(self, height: int, width: int):
        """(options, height, width) of the next coarser level, or None for a plain sweep."""
        if self.levels <= 0 or min(height, width) < 2 * _MIN_COARSE_SIDE or self.num_depths < 16:
            return None
        return replace(self, num_depths=self.num_depths // 2, levels=self.levels - 1), (height + 1) // 2, (width + 1) // 2


_MIN_COARSE_SIDE = 32


def _box(x: np.ndarray, k: int) -> np.ndarray:
    """Mean over a k x k window (the border pixels replicated)."""
    return cv2.boxFilter(x, cv2.CV_32F, (k, k), borderType=cv2.BORDER_REPLICATE)


def _ncc_against(warped: np.ndarray, outside: np.ndarray, r: np.ndarray, mu_r, std_r, k: int) -> np.ndarray:
    """(H, W) float32 cost 1 - NCC of the warped source against the reference, 2 outside."""
    mu_w = _box(warped, k)
    sq_w = cv2.sqrBoxFilter(warped, cv2.CV_32F, (k, k), borderType=cv2.BORDER_REPLICATE)
    cross = _box(warped * r, k)
    c = np.empty_like(mu_w)
    ncc_cost(mu_w, sq_w, cross, mu_r, std_r, outside, c)
    return c


# COLMAP's pixel centres are at +0.5, OpenCV's at integers: a map between them
_TO_CV = np.array([[1.0, 0, -0.5], [0, 1.0, -0.5], [0, 0, 1.0]])
_FROM_CV = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])


def plane_homography(ref: Camera, src: Camera, depth: float) -> np.ndarray:
    """(3, 3) map from ref's OpenCV pixel coordinates to src's, through the plane z = depth
    of ref's camera frame: H = K_s (R + t e3^T / d) K_r^-1 between the COLMAP conventions."""
    R = src.R @ ref.R.T
    t = src.t - R @ ref.t
    H = src.K @ (R + np.outer(t, [0.0, 0.0, 1.0 / depth])) @ np.linalg.inv(ref.K)
    return _TO_CV @ H @ _FROM_CV


class _Source:
    """A source image and its cost against the reference, for one plane or per pixel."""

    def __init__(self, ref: Camera, cam: Camera, img: np.ndarray):
        self.cam, self.img = cam, np.ascontiguousarray(img, np.float32)
        self.ones = np.ones(img.shape, np.uint8)
        R = cam.R @ ref.R.T  # reference camera frame -> source camera frame
        t = cam.t - R @ ref.t
        self.A = cam.K @ R @ np.linalg.inv(ref.K)
        self.e = cam.K @ t

    def plane_cost(self, ref: Camera, r: np.ndarray, mu_r, std_r, depth: float, k: int) -> np.ndarray:
        """(H, W) float32 cost 1 - NCC in [0, 2] on the plane z = depth; 2 where the plane
        point falls outside the source image or behind the source."""
        H, W = r.shape
        M = plane_homography(ref, self.cam, depth)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        # the border replicated, as far as the window reaches; which pixels fall outside
        # the source, from a nearest-neighbour warp of ones (cheap in uint8)
        warped = cv2.warpPerspective(self.img, M, (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        outside = cv2.warpPerspective(self.ones, M, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0) == 0
        # the third row of M is the projective depth: the plane point is in front of the source where > 0
        corners = np.array([[0, 0, 1], [W - 1, 0, 1], [0, H - 1, 1], [W - 1, H - 1, 1]], float) @ M[2]
        if corners.min() <= 0:
            y, x = np.mgrid[0:H, 0:W]
            outside |= (M[2, 0] * x + M[2, 1] * y + M[2, 2]) <= 0
        return _ncc_against(warped, outside.view(np.uint8), r, mu_r, std_r, k)

    def pixel_cost(self, r: np.ndarray, mu_r, std_r, inv_depth: np.ndarray, k: int) -> np.ndarray:
        """(H, W) float32 cost 1 - NCC with every reference pixel at its own inverse depth
        inv_depth (H, W) (1/m); 2 where outside the source or behind it."""
        warped = np.empty(r.shape, np.float32)
        outside = np.empty(r.shape, np.uint8)
        warp_at_inverse_depths(self.img, self.A, self.e, inv_depth, warped, outside)
        return _ncc_against(warped, outside, r, mu_r, std_r, k)


def mean_of_smallest(costs: list[np.ndarray], n: int) -> np.ndarray:
    """Per pixel, the mean of the n smallest of S (H, W) arrays."""
    out = np.empty(costs[0].shape, np.float32)
    mean_of_smallest_stack(np.stack(costs).astype(np.float32, copy=False), n, out)
    return out


def _running_minimum(costs, count: int, shape, workers: int, progress=None):
    """Feed the hypotheses 0..count-1 (`costs(i)` -> (H, W) cost), `workers` at a time on
    threads, into a running minimum: (best cost, its index, the costs at index - 1 and
    index + 1 for the parabola; 2 where there is none)."""
    best = np.full(shape, np.inf, np.float32)
    idx = np.zeros(shape, np.int32)
    lo = np.full(shape, 2.0, np.float32)  # cost at idx - 1
    hi = np.full(shape, 2.0, np.float32)  # cost at idx + 1
    prev = np.full(shape, 2.0, np.float32)
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for start in range(0, count, workers):
            chunk = range(start, min(count, start + workers))
            for i, c in zip(chunk, pool.map(costs, chunk)):
                np.copyto(hi, c, where=idx == i - 1)
                better = c < best
                np.copyto(best, c, where=better)
                np.copyto(idx, i, where=better)
                np.copyto(lo, prev, where=better)
                np.copyto(hi, 2.0, where=better)
                prev = c
            if progress is not None:
                progress(len(chunk))
    return best, idx, lo, hi


@dataclass
class _Minimum:
    """Per pixel (H, W), a search's lowest cost, its inverse depth (1/m, float32) and
    whether it lies inside the search (a minimum at an edge of a search is no minimum)."""

    best: np.ndarray
    q: np.ndarray
    interior: np.ndarray

    def rank(self) -> np.ndarray:
        """A minimum inside its search before one at an edge, then the lower cost."""
        return np.where(self.interior, self.best, self.best + 4.0)

    def take_better(self, other: "_Minimum") -> None:
        """Keep, pixel by pixel, whichever of self and other ranks first."""
        better = other.rank() < self.rank()
        for mine, theirs in ((self.best, other.best), (self.q, other.q), (self.interior, other.interior)):
            np.copyto(mine, theirs, where=better)


def _parabola(best, lo, hi, interior) -> np.ndarray:
    """Sub-hypothesis offset in [-0.5, 0.5] of the minimum through the three costs."""
    denom = lo - 2 * best + hi
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where((denom > 1e-9) & interior, 0.5 * (lo - hi) / denom, 0.0)
    return np.clip(offset, -0.5, 0.5)


def _inverse_depth(ref, ref_img, srcs: list[_Source], inv: np.ndarray, opt: SweepOptions, workers: int, progress=None):
    """The best inverse depth (H, W) float32 of every pixel over the hypotheses `inv`
    (1/m, uniform) against the sources `srcs` (built for `ref`), its NCC, whether it is
    interior to the hypotheses searched (a minimum at the edge of a search is no minimum),
    and the window's intensity spread."""
    H, W = ref_img.shape
    k = opt.window
    r = np.ascontiguousarray(ref_img, np.float32)
    mu_r = _box(r, k)
    std_r = np.sqrt(np.maximum(_box(r * r, k) - mu_r * mu_r, 0))
    n_best = opt.scored(len(srcs))
    step = inv[1] - inv[0] if len(inv) > 1 else 0.0
    coarse = opt.coarse(H, W)
    if coarse is None:
        def cost(i: int) -> np.ndarray:
            d = float(1.0 / inv[i])
            return mean_of_smallest([s.plane_cost(ref, r, mu_r, std_r, d, k) for s in srcs], n_best)

        best, idx, lo, hi = _running_minimum(cost, len(inv), (H, W), workers, progress)
        interior = (idx > 0) & (idx < len(inv) - 1)
        q = inv[idx] + _parabola(best, lo, hi, interior) * step
        return q.astype(np.float32), 1.0 - best, interior, std_r
    # the coarser level's answer (its inverse depth, bilinear: a slanted surface stays
    # slanted), then searches around it and around the good matches near poor ones
    copt, h, w = coarse
    ref_small = ref.scaled(w, h)
    small = [_Source(ref_small, s.cam.scaled(w, h), cv2.resize(s.img, (w, h), interpolation=cv2.INTER_AREA)) for s in srcs]
    q_coarse, _, _, _ = _inverse_depth(ref_small, cv2.resize(r, (w, h), interpolation=cv2.INTER_AREA), small,
                                       np.linspace(inv[0], inv[-1], copt.num_depths), copt, workers, progress)
    lo_q, hi_q = min(inv[0], inv[-1]), max(inv[0], inv[-1])
    rad = opt.refine_radius

    def search_around(start: np.ndarray) -> _Minimum:
        """The minimum over the 2 rad + 1 hypotheses start + o * step, o = -rad..rad,
        every pixel at its own inverse depth."""
        centre = (np.clip(start, lo_q, hi_q) - inv[0]) / step  # on this level's hypothesis grid
        base = (inv[0] + (centre - rad) * step).astype(np.float32)

        def cost(o: int) -> np.ndarray:
            q = base + np.float32(o * step)
            return mean_of_smallest([s.pixel_cost(r, mu_r, std_r, q, k) for s in srcs], n_best)

        best, idx, lo, hi = _running_minimum(cost, 2 * rad + 1, (H, W), workers, progress)
        grid = centre - rad + idx
        interior = (idx > 0) & (idx < 2 * rad) & (grid > 0.5) & (grid < len(inv) - 1.5)
        q = base + (idx + _parabola(best, lo, hi, interior)) * step
        return _Minimum(best, q.astype(np.float32), interior)

    found = search_around(cv2.resize(q_coarse, (W, H), interpolation=cv2.INTER_LINEAR))
    for side in opt.reseed_windows:
        good = ((1.0 - found.best >= opt.min_ncc) & found.interior).astype(np.float32)
        total = cv2.boxFilter(found.q * good, cv2.CV_32F, (side, side), borderType=cv2.BORDER_REPLICATE)
        share = cv2.boxFilter(good, cv2.CV_32F, (side, side), borderType=cv2.BORDER_REPLICATE)
        found.take_better(search_around(np.where(share > 1e-3, total / np.maximum(share, 1e-3), found.q)))
    return found.q, 1.0 - found.best, found.interior, std_r


def plane_sweep(
    ref: Camera,
    ref_img: np.ndarray,
    sources: list[tuple[Camera, np.ndarray]],
    depth_range: tuple[float, float],
    opt: SweepOptions,
    progress=None,
    guide: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) and NCC score (H, W) of `ref`; depth 0 where filtered out.

    With opt.levels > 0 the sweep runs coarse to fine: the full set of hypotheses only at
    the coarsest level, each finer level searching around the coarser answer. guide
    (H, W, C) float32 in [0, 1], the reference photo in colour: what the edge pass
    (opt.edges) weighs its windows by; ref_img where None."""
    inv = np.linspace(1.0 / depth_range[0], 1.0 / depth_range[1], opt.num_depths)
    workers = os.cpu_count() or 1
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # the hypotheses run in parallel already; OpenCV's own threads only add overhead
    try:
        srcs = [_Source(ref, cam, img) for cam, img in sources]
        q, ncc, interior, std_r = _inverse_depth(ref, ref_img, srcs, inv, opt, workers, progress)
        if opt.edges:
            refine_depth_edges(ref_img, ref_img if guide is None else guide, srcs, q, ncc, interior, opt, workers)
    finally:
        cv2.setNumThreads(cv_threads)
    keep = (ncc >= opt.min_ncc) & (std_r >= opt.min_texture_std) & interior & (q > 0)
    depth = np.where(keep, 1.0 / np.where(q > 0, q, 1.0), 0.0)
    return depth.astype(np.float32), ncc.astype(np.float32)


EDGE_GAP = 0.1  # a window whose good inverse depths span more than this (relative) holds a depth edge
# the weighted window reaches one pixel beyond the matching window and takes every other
# pixel (25 of 9 x 9 for a 7-pixel window): as accurate as all 49 of 7 x 7, at half the cost
EDGE_STEP = 2
EDGE_SIGMA = 0.05  # colour difference (0..1, largest channel) at which a window pixel's weight falls by 1/e


def refine_depth_edges(ref_img, guide, srcs: list[_Source], q, ncc, interior, opt: SweepOptions, workers: int) -> int:
    """Re-decide, in place, the inverse depth q (H, W) (and ncc, interior) of every pixel
    whose window holds a depth edge among the good matches (NCC >= min_ncc, interior).

    A square window straddling a foreground edge matches at the foreground's depth, so the
    sweep widens the foreground by up to half a window onto the background behind it. Here
    each such pixel scores its own inverse depth, the window's nearest and its farthest
    with a window weighted by colour likeness to its centre in `guide` (H, W, C)
    (weighted_ncc_cost), and takes the best (the mean over the opt.scored_sources best of
    the sources `srcs`, built for the reference, as the sweep). Returns how many pixels
    changed."""
    rad = opt.window // 2 + 1  # the weighted window's half side (EDGE_STEP)
    good = (ncc >= opt.min_ncc) & interior & (q > 0)
    kernel = np.ones((opt.window, opt.window), np.uint8)
    near = cv2.dilate(np.where(good, q, 0.0).astype(np.float32), kernel)
    far = cv2.erode(np.where(good, q, np.float32(1e30)).astype(np.float32), kernel)
    vs, us = np.nonzero((far < 1e29) & (near > far * (1.0 + EDGE_GAP)))
    if len(vs) == 0:
        return 0
    own = q[vs, us]
    cand = np.stack([own, near[vs, us], far[vs, us]], 1).astype(np.float32)
    # a pixel at its window's nearest or farthest depth already (within a fifth of the gap)
    # has one candidate fewer to score (the kernel copies a candidate equal to its own)
    cand = np.where(np.abs(cand - own[:, None]) <= 0.2 * EDGE_GAP * own[:, None], own[:, None], cand).astype(np.float32)
    r = np.ascontiguousarray(ref_img, np.float32)
    g = np.ascontiguousarray(guide if guide.ndim == 3 else guide[..., None], np.float32)
    costs = np.empty((len(srcs),) + cand.shape, np.float32)  # (S, B, C)
    chunks = np.array_split(np.arange(len(vs)), workers)

    def score(task) -> None:
        s, idx = task
        out = np.empty((len(idx), cand.shape[1]), np.float32)
        weighted_ncc_cost(r, g, srcs[s].img, srcs[s].A, srcs[s].e, us[idx].astype(np.int64), vs[idx].astype(np.int64),
                          np.ascontiguousarray(cand[idx]), rad, EDGE_STEP, np.float32(EDGE_SIGMA), out)
        costs[s, idx] = out

    with ThreadPoolExecutor(max_workers=workers) as pool:
        list(pool.map(score, [(s, idx) for s in range(len(srcs)) for idx in chunks]))
    agg = mean_of_smallest(list(costs), opt.scored(len(srcs)))  # (B, C)
    best = np.argmin(agg, axis=1)
    moved = best > 0
    vs, us, best = vs[moved], us[moved], best[moved]
    q[vs, us] = cand[moved, best]
    ncc[vs, us] = 1.0 - agg[moved, best]
    interior[vs, us] = True
    return int(moved.sum())


def views_required(asked: int, others: int) -> int:
    """How many other views must confirm a depth when `asked` are asked for and `others`
    could: never more than there are (at least one)."""
    return min(asked, max(1, others))


def consistency_neighbours(cams: dict[str, Camera], k: int) -> dict[str, list[str]]:
    """Per view, the k other views whose centres are nearest its own: those it is checked
    against."""
    return {n: sorted((o for o in cams if o != n), key=lambda o: np.linalg.norm(cams[o].center - cams[n].center))[:k] for n in cams}


def geometric_filter(
    cams: dict[str, Camera],
    depths: dict[str, np.ndarray],
    neighbours: dict[str, list[str]],
    max_reproj_px: float = 1.0,
    max_rel_depth: float = 0.01,
    min_consistent: int = 2,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Keep a depth where >= min_consistent neighbouring views agree (forward-backward check:
    the reference pixel's point, projected into the neighbour, read back at the neighbour's
    depth and projected into the reference again, lands within max_reproj_px of the pixel
    and within max_rel_depth of its depth).

    Returns the filtered depths and, per view, (H, W) uint8 counts: the neighbours that
    agree, and the neighbours whose filtered depth lies beyond the kept point (they see
    through it: evidence that it floats in empty space).
    """
    consistent, _ = _compare_with_neighbours(cams, depths, neighbours, max_reproj_px, max_rel_depth)
    out = {}
    for name, d in depths.items():
        others = [o for o in neighbours.get(name, []) if o in depths]
        need = views_required(min_consistent, len(others))
        out[name] = np.where(consistent[name] >= need, d, 0.0).astype(np.float32)
    # free space is judged against the filtered maps: a neighbour's own wrong depths would
    # otherwise count against right points
    _, seen_through = _compare_with_neighbours(cams, out, neighbours, max_reproj_px, max_rel_depth)
    return out, consistent, seen_through


def _compare_with_neighbours(cams, depths, neighbours, max_reproj_px, max_rel_depth):
    """Per view, (H, W) uint8: the neighbours consistent with each depth, the neighbours
    that see through it (_consistency_kernel.count_consistent)."""
    from ._consistency_kernel import count_consistent

    consistent, seen_through = {}, {}
    for name, d in depths.items():
        ref = cams[name]
        count = np.zeros(d.shape, np.int32)
        through = np.zeros(d.shape, np.int32)
        for other in (o for o in neighbours.get(name, []) if o in depths):
            src = cams[other]
            R = src.R @ ref.R.T  # ref camera frame -> src camera frame
            t = src.t - R @ ref.t
            count_consistent(
                np.ascontiguousarray(d, np.float32), np.ascontiguousarray(depths[other], np.float32),
                np.linalg.inv(ref.K), src.K, ref.K, np.linalg.inv(src.K), R, t, R.T, -R.T @ t,
                float(max_reproj_px), float(max_rel_depth), count, through,
            )
        consistent[name] = np.minimum(count, 255).astype(np.uint8)
        seen_through[name] = np.minimum(through, 255).astype(np.uint8)
    return consistent, seen_through


def normals_from_depth(cam: Camera, depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals in camera coordinates, facing the camera (z < 0); 0 where unknown."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    Kinv = np.linalg.inv(cam.K)
    rays = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1) @ Kinv.T
    P = rays * depth[..., None]
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), 0.0)
    flip = n[..., 2] > 0
    n[flip] *= -1
    valid = depth > 0
    valid[:, 1:-1] &= (depth[:, 2:] > 0) & (depth[:, :-2] > 0)
    valid[1:-1] &= (depth[2:] > 0) & (depth[:-2] > 0)
    valid[[0, -1]] = False
    valid[:, [0, -1]] = False
    n[~valid] = 0
    return n.astype(np.float32)
