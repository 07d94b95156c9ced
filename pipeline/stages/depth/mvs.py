"""Plane-sweep multi-view stereo on the CPU (OpenCV), with geometric-consistency filtering.

For a reference view: fronto-parallel planes at `num_depths` depths uniform in inverse
depth over the range of the SfM points it sees; each source image is warped onto every
plane (a homography, cv2.warpPerspective), compared with the reference by zero-mean NCC
in a square window (box filters), and the per-source costs 1 - NCC are aggregated as the
mean of the best half (robust to occlusion). The winner is refined to sub-hypothesis
precision by a parabola through its neighbours in inverse depth. Pixels with weak texture
(window standard deviation below `min_texture_std`) or a poor match (NCC below `min_ncc`)
get no depth. `geometric_filter` then keeps only depths that `min_consistent` other views
agree with (reprojection error in pixels and relative depth error).

The sweep keeps a running minimum over the hypotheses (and the costs either side of it for
the parabola), so its memory is a few images, not one cost volume; the hypotheses are
scored a few at a time on a thread pool (OpenCV and numpy release the GIL).

Shapes: images (H, W) float32 gray in [0, 1]; depth (H, W) float32 z-depth, 0 = none.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from ...geometry.camera import Camera


@dataclass(frozen=True)
class SweepOptions:
    num_depths: int = 160
    window: int = 7
    min_ncc: float = 0.5
    min_texture_std: float = 0.015


def _box(x: np.ndarray, k: int) -> np.ndarray:
    """Mean over a k x k window (the border pixels replicated)."""
    return cv2.boxFilter(x, cv2.CV_32F, (k, k), borderType=cv2.BORDER_REPLICATE)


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
    """A source image and the per-hypothesis NCC cost against the reference."""

    def __init__(self, cam: Camera, img: np.ndarray):
        self.cam, self.img = cam, np.ascontiguousarray(img, np.float32)
        self.ones = np.ones(img.shape, np.uint8)

    def cost(self, ref: Camera, r: np.ndarray, mu_r, std_r, depth: float, k: int) -> np.ndarray:
        """(H, W) float32 cost 1 - NCC in [0, 2]; 2 where the plane point falls outside the
        source image or behind the source."""
        H, W = r.shape
        M = plane_homography(ref, self.cam, depth)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        # the border replicated, as far as the window reaches; which pixels fall outside
        # the source, from a nearest-neighbour warp of ones (cheap in uint8)
        warped = cv2.warpPerspective(self.img, M, (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        outside = cv2.warpPerspective(self.ones, M, (W, H), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                                      borderMode=cv2.BORDER_CONSTANT, borderValue=0) == 0
        mu_w = _box(warped, k)
        var_w = cv2.sqrBoxFilter(warped, cv2.CV_32F, (k, k), borderType=cv2.BORDER_REPLICATE)
        var_w -= mu_w * mu_w
        np.maximum(var_w, 0, out=var_w)
        cov = _box(warped * r, k)
        cov -= mu_w * mu_r
        np.sqrt(var_w, out=var_w)
        var_w *= std_r
        var_w += 1e-6
        cov /= var_w
        c = np.subtract(1.0, cov, dtype=np.float32)
        np.clip(c, 0.0, 2.0, out=c)
        np.copyto(c, 2.0, where=outside)
        # the third row of M is the projective depth: the plane point is in front of the source where > 0
        corners = np.array([[0, 0, 1], [W - 1, 0, 1], [0, H - 1, 1], [W - 1, H - 1, 1]], float) @ M[2]
        if corners.min() <= 0:
            y, x = np.mgrid[0:H, 0:W]
            c[(M[2, 0] * x + M[2, 1] * y + M[2, 2]) <= 0] = 2.0
        return c


def mean_of_smallest(costs: list[np.ndarray], n: int) -> np.ndarray:
    """Per pixel, the mean of the n smallest of S (H, W) arrays: the sum less the S - n
    largest, which S - n bubble passes of elementwise max/min move to the end."""
    a = [c.copy() for c in costs]
    s = len(a)
    for p in range(s - n):
        for j in range(s - 1 - p):
            hi = np.maximum(a[j], a[j + 1])
            np.minimum(a[j], a[j + 1], out=a[j])
            a[j + 1] = hi
    total = a[0].copy()
    for x in a[1:n]:
        total += x
    total /= n
    return total


def plane_sweep(
    ref: Camera,
    ref_img: np.ndarray,
    sources: list[tuple[Camera, np.ndarray]],
    depth_range: tuple[float, float],
    opt: SweepOptions,
    progress=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) and NCC score (H, W) of `ref`; depth 0 where filtered out."""
    H, W = ref_img.shape
    k = opt.window
    r = np.ascontiguousarray(ref_img, np.float32)
    mu_r = _box(r, k)
    std_r = np.sqrt(np.maximum(_box(r * r, k) - mu_r * mu_r, 0))
    inv = np.linspace(1.0 / depth_range[0], 1.0 / depth_range[1], opt.num_depths)
    n_best = max(1, (len(sources) + 1) // 2)
    srcs = [_Source(cam, img) for cam, img in sources]
    best = np.full((H, W), np.inf, np.float32)
    idx = np.zeros((H, W), np.int32)
    lo = np.full((H, W), 2.0, np.float32)  # cost at idx - 1
    hi = np.full((H, W), 2.0, np.float32)  # cost at idx + 1
    prev = np.full((H, W), 2.0, np.float32)
    def hypothesis_cost(d: float) -> np.ndarray:
        return mean_of_smallest([s.cost(ref, r, mu_r, std_r, d, k) for s in srcs], n_best)

    workers = os.cpu_count() or 1
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)  # the hypotheses run in parallel already; OpenCV's own threads only add overhead
    try:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            depths = 1.0 / inv
            for start in range(0, len(depths), workers):
                chunk = depths[start : start + workers]
                for i, c in enumerate(pool.map(hypothesis_cost, [float(d) for d in chunk]), start):
                    np.copyto(hi, c, where=idx == i - 1)
                    better = c < best
                    np.copyto(best, c, where=better)
                    np.copyto(idx, i, where=better)
                    np.copyto(lo, prev, where=better)
                    np.copyto(hi, 2.0, where=better)
                    prev = c
                if progress is not None:
                    progress(len(chunk))
    finally:
        cv2.setNumThreads(cv_threads)
    denom = lo - 2 * best + hi
    interior = (idx > 0) & (idx < opt.num_depths - 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.where((denom > 1e-9) & interior, 0.5 * (lo - hi) / denom, 0.0)
    offset = np.clip(offset, -0.5, 0.5)
    step = inv[1] - inv[0] if opt.num_depths > 1 else 0.0
    depth = 1.0 / (inv[idx] + offset * step)
    ncc_best = 1.0 - best
    keep = (ncc_best >= opt.min_ncc) & (std_r >= opt.min_texture_std) & interior
    depth = np.where(keep, depth, 0.0)
    return depth.astype(np.float32), ncc_best.astype(np.float32)


def geometric_filter(
    cams: dict[str, Camera],
    depths: dict[str, np.ndarray],
    neighbours: dict[str, list[str]],
    max_reproj_px: float = 1.0,
    max_rel_depth: float = 0.01,
    min_consistent: int = 2,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Keep a depth where >= min_consistent neighbouring views agree (forward-backward check:
    the reference pixel's point, projected into the neighbour, read back at the neighbour's
    depth and projected into the reference again, lands within max_reproj_px of the pixel
    and within max_rel_depth of its depth).

    Returns filtered depths and per-pixel counts of consistent views (H, W) uint8.
    """
    from ._consistency_kernel import count_consistent

    out, counts = {}, {}
    for name, d in depths.items():
        ref = cams[name]
        H, W = d.shape
        count = np.zeros((H, W), np.int32)
        others = [o for o in neighbours.get(name, []) if o in depths]
        for other in others:
            src = cams[other]
            R = src.R @ ref.R.T  # ref camera frame -> src camera frame
            t = src.t - R @ ref.t
            count_consistent(
                np.ascontiguousarray(d, np.float32), np.ascontiguousarray(depths[other], np.float32),
                np.linalg.inv(ref.K), src.K, ref.K, np.linalg.inv(src.K), R, t, R.T, -R.T @ t,
                float(max_reproj_px), float(max_rel_depth), count,
            )
        need = min(min_consistent, max(1, len(others)))
        out[name] = np.where(count >= need, d, 0.0).astype(np.float32)
        counts[name] = np.minimum(count, 255).astype(np.uint8)
    return out, counts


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
