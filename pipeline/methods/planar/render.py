"""Rendering with Photo Tourism planar proxies.

For a novel camera, the k training photos nearest in viewing direction and position are
warped into it through their planes (a homography each) and blended. The per-photo weight
is unstructured-lumigraph style: w_i = (1 - c_i / c_(k+1))^2 for the k best costs c_i
(angle between viewing directions in radians + distance between centres over the scene
radius), so a photo's weight reaches zero exactly when it leaves the k best: weights change
continuously along a path and nothing pops. Per pixel, each photo's weight is multiplied by
a feather that fades to zero at its image border; pixels no photo covers get the background. Coverage (alpha) uses a one-pixel ramp, so the frame edges are not greyed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry.camera import Camera
from ...render import BACKGROUND, RenderResult, view_costs
from .warp_kernel import accumulate_view


FEATHER_FRACTION = 0.08  # of the smaller image side


@dataclass
class PlanarView:
    """A training photo and its plane n . X + d = 0 (world coordinates)."""

    camera: Camera
    normal: np.ndarray  # (3,) world
    offset: float  # d
    image: np.ndarray  # (H, W, 3) float32
    feather_px: float  # blending weight ramps from 0 at the border to 1 this far inside

    @classmethod
    def of(cls, camera: Camera, normal, offset: float, image: np.ndarray) -> "PlanarView":
        feather_px = max(1.0, FEATHER_FRACTION * min(image.shape[:2]))
        return cls(camera, np.asarray(normal, np.float64), float(offset), np.ascontiguousarray(image, np.float32), feather_px)


def blend_weights(costs: np.ndarray, k: int) -> dict[int, float]:
    """Indices of the k cheapest views -> weight (1 - c / c_(k+1))^2, continuous in the costs.
    Views of infinite cost are left out."""
    order = np.array([i for i in np.argsort(costs) if np.isfinite(costs[i])], np.int64)
    if len(order) == 0:
        return {}
    if len(order) > k:
        ref = costs[order[k]]
    else:
        ref = costs[order[-1]] * 1.5 + 1e-6
    ref = max(ref, 1e-9)
    out = {}
    for i in order[:k]:
        w = (1.0 - costs[i] / ref) ** 2
        if w > 0:
            out[int(i)] = float(w)
    if not out:  # all costs equal: share evenly
        out = {int(i): 1.0 for i in order[:k]}
    return out


def plane_homography(src: Camera, dst: Camera, normal: np.ndarray, offset: float):
    """Homography taking dst pixels to src pixels through the world plane n.X + d = 0,
    with the plane's normal and distance in dst's frame. Returns (H, n_dst, delta) or None
    when the plane passes through dst's centre."""
    n = dst.R @ normal
    delta = float(n @ dst.t - offset)
    if abs(delta) < 1e-9:
        return None
    if delta < 0:
        n, delta = -n, -delta
    R = src.R @ dst.R.T
    t = src.t - R @ dst.t
    H = src.K @ (R + np.outer(t, n) / delta) @ np.linalg.inv(dst.K)
    return H, n, delta


class PlanarRenderer:
    """Blends the k photos nearest the target camera, each warped through its plane."""

    def __init__(self, views: list[PlanarView], radius: float, k: int = 3, background=BACKGROUND):
        if k < 2:
            raise ValueError("planar blending needs k >= 2: with one view, the choice pops when two views tie")
        self.views = views
        self.radius = radius
        self.k = k
        self.background = np.asarray(background, np.float32)

    def render(self, camera: Camera) -> RenderResult:
        return self.render_without(camera, None)

    def render_without(self, camera: Camera, name: str | None) -> RenderResult:
        """The render from every photo but the one called `name` (a leave-one-out check of
        how well the other photos explain a training view)."""
        H, W = camera.height, camera.width
        costs = view_costs([v.camera for v in self.views], camera, self.radius)
        costs = np.where([v.camera.name == name for v in self.views], np.inf, costs)
        weights = blend_weights(costs, self.k)
        acc = np.zeros((H, W, 3), np.float32)
        wsum = np.zeros((H, W), np.float32)
        dsum = np.zeros((H, W), np.float32)
        cover = np.zeros((H, W), np.float32)
        Kinv = np.linalg.inv(camera.K)
        for i, w in weights.items():
            view = self.views[i]
            hom = plane_homography(view.camera, camera, view.normal, view.offset)
            if hom is None:
                continue
            Hm, n, delta = hom
            accumulate_view(view.image, Hm, n @ Kinv, delta, w, view.feather_px, acc, wsum, dsum, cover)
        covered = (wsum > 1e-8) & (cover > 0)
        safe = np.where(covered, wsum, 1.0)
        rgb = acc / safe[..., None]
        alpha = np.where(covered, cover, 0.0).astype(np.float32)
        rgb = rgb * alpha[..., None] + self.background * (1.0 - alpha[..., None])
        depth = np.where(covered, dsum / safe, 0.0).astype(np.float32)
        return RenderResult(rgb.astype(np.float32), alpha, depth)
