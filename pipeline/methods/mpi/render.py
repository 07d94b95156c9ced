"""Rendering multiplane images: one numba pass per pixel samples each plane through its
homography (bilinear, premultiplied RGBA in uint8) and composites front to back until
the pixel is opaque, which also gives the coverage and the expected depth. With several MPIs the
nearest two (pipeline.render.view_costs) are rendered and blended by inverse cost, as
Local Light Field Fusion blends its local MPIs.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ...geometry.camera import Camera
from ...render import BACKGROUND, RenderResult, view_costs
from .planes import Mpi


@njit(cache=True, parallel=True, fastmath=True)
def render_planes(planes, homographies, num, den_coeffs, background, rgb, cover, depth):
    """Warp and composite in one pass, front to back, stopping where a pixel is opaque.

    planes (D, PH, PW, 4) uint8 premultiplied RGBA, nearest first; homographies (D, 3, 3)
    take target pixels to plane pixels (COLMAP convention, centres at +0.5); plane i's
    z-depth at target pixel (u, v) is num[i] / (den_coeffs . (u, v, 1)). Writes rgb (H, W, 3)
    float32 over `background`, cover (H, W) and the expected depth (H, W), 0 where empty.
    Sampling is bilinear with transparent black outside the planes."""
    D, PH, PW, _ = planes.shape
    H, W = cover.shape
    for y in prange(H):
        v = y + 0.5
        for x in range(W):
            u = x + 0.5
            t = 1.0
            r = 0.0
            g = 0.0
            b = 0.0
            z = 0.0
            for i in range(D):
                h = homographies[i]
                pz = h[2, 0] * u + h[2, 1] * v + h[2, 2]
                if pz <= 0.0:
                    continue
                px = (h[0, 0] * u + h[0, 1] * v + h[0, 2]) / pz - 0.5
                py = (h[1, 0] * u + h[1, 1] * v + h[1, 2]) / pz - 0.5
                if px <= -1.0 or py <= -1.0 or px >= PW or py >= PH:
                    continue
                x0 = int(np.floor(px))
                y0 = int(np.floor(py))
                fx = px - x0
                fy = py - y0
                if x0 >= 0 and y0 >= 0 and x0 + 1 < PW and y0 + 1 < PH:
                    # all four taps inside (the common case): no bounds checks
                    w00 = (1.0 - fx) * (1.0 - fy)
                    w01 = fx * (1.0 - fy)
                    w10 = (1.0 - fx) * fy
                    w11 = fx * fy
                    a = (w00 * planes[i, y0, x0, 3] + w01 * planes[i, y0, x0 + 1, 3]
                         + w10 * planes[i, y0 + 1, x0, 3] + w11 * planes[i, y0 + 1, x0 + 1, 3])
                    if a <= 0.0:
                        continue
                    s0 = (w00 * planes[i, y0, x0, 0] + w01 * planes[i, y0, x0 + 1, 0]
                          + w10 * planes[i, y0 + 1, x0, 0] + w11 * planes[i, y0 + 1, x0 + 1, 0])
                    s1 = (w00 * planes[i, y0, x0, 1] + w01 * planes[i, y0, x0 + 1, 1]
                          + w10 * planes[i, y0 + 1, x0, 1] + w11 * planes[i, y0 + 1, x0 + 1, 1])
                    s2 = (w00 * planes[i, y0, x0, 2] + w01 * planes[i, y0, x0 + 1, 2]
                          + w10 * planes[i, y0 + 1, x0, 2] + w11 * planes[i, y0 + 1, x0 + 1, 2])
                    s3 = a
                else:
                    s0 = 0.0
                    s1 = 0.0
                    s2 = 0.0
                    s3 = 0.0
                    for dy in range(2):
                        yy = y0 + dy
                        if yy < 0 or yy >= PH:
                            continue
                        wy = fy if dy == 1 else 1.0 - fy
                        for dx in range(2):
                            xx = x0 + dx
                            if xx < 0 or xx >= PW:
                                continue
                            w = wy * (fx if dx == 1 else 1.0 - fx)
                            s0 += w * planes[i, yy, xx, 0]
                            s1 += w * planes[i, yy, xx, 1]
                            s2 += w * planes[i, yy, xx, 2]
                            s3 += w * planes[i, yy, xx, 3]
                a = s3 / 255.0
                if a <= 0.0:
                    continue
                r += t * s0 / 255.0
                g += t * s1 / 255.0
                b += t * s2 / 255.0
                z += t * a * num[i]
                t *= 1.0 - a
                if t < 1e-3:
                    break
            c = 1.0 - t
            rgb[y, x, 0] = r + t * background[0]
            rgb[y, x, 1] = g + t * background[1]
            rgb[y, x, 2] = b + t * background[2]
            cover[y, x] = c
            den = den_coeffs[0] * u + den_coeffs[1] * v + den_coeffs[2]
            depth[y, x] = z / (c * den) if c > 1e-6 and den > 0 else 0.0


def render_mpi(mpi: Mpi, target: Camera, background: np.ndarray) -> RenderResult:
    """One MPI seen from `target`: colour over `background` (3,), coverage, expected depth."""
    H, W = target.height, target.width
    num, den_coeffs = mpi.grid.depth_in(target)
    rgb = np.empty((H, W, 3), np.float32)
    cover = np.empty((H, W), np.float32)
    depth = np.empty((H, W), np.float32)
    render_planes(mpi.planes, mpi.grid.homographies(target), num, den_coeffs, np.asarray(background, np.float64), rgb, cover, depth)
    return RenderResult(np.clip(rgb, 0, 1), np.clip(cover, 0, 1), depth)


class MpiRenderer:
    """The nearest MPIs of the target, blended by inverse view cost. radius: the scene
    radius (scene units) that scales camera distances in view_costs."""

    def __init__(self, mpis: list[Mpi], radius: float, blend: int = 2, background=BACKGROUND):
        self.mpis = mpis
        self.radius = radius
        self.blend = blend
        self.background = np.asarray(background, np.float32)

    def render(self, camera: Camera) -> RenderResult:
        costs = view_costs([m.grid.camera for m in self.mpis], camera, self.radius)
        order = np.argsort(costs)[: self.blend]
        if len(order) == 1:
            return render_mpi(self.mpis[order[0]], camera, self.background)
        w = 1.0 / np.maximum(costs[order], 1e-6)
        w = w / w.sum()
        parts = [render_mpi(self.mpis[i], camera, self.background) for i in order]
        rgb = sum(wi * p.rgb for wi, p in zip(w, parts))
        cover = sum(wi * p.alpha for wi, p in zip(w, parts))
        depth = np.where(cover > 1e-6, sum(wi * p.alpha * p.depth for wi, p in zip(w, parts)) / np.maximum(cover, 1e-6), 0.0)
        return RenderResult(rgb.astype(np.float32), cover.astype(np.float32), depth.astype(np.float32))
