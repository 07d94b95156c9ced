"""The forward-backward consistency test of mvs.geometric_filter as one numba kernel
(parallel over rows): imported when depth maps are filtered, not with the registry."""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True)
def count_consistent(d_ref, d_src, Kr_inv, Ks, Kr, Ks_inv, R, t, Rb, tb, max_px, max_rel, count, seen_through):
    """Add 1 to count[i, j] where ref pixel (i, j) agrees with the source view, and to
    seen_through[i, j] where the source sees farther than the pixel's point along its ray
    (by more than max_rel): the point lies in space the source sees as empty.

    d_ref (H, W), d_src (Hs, Ws) float32 z-depth (0 = none); intrinsics (3, 3); R, t take
    ref camera coordinates to the source's, Rb, tb back; count, seen_through (H, W) int32.
    Pixel centres at +0.5 (COLMAP).
    """
    H, W = d_ref.shape
    Hs, Ws = d_src.shape
    for i in prange(H):
        for j in range(W):
            z = d_ref[i, j]
            if z <= 0:
                continue
            u = j + 0.5
            v = i + 0.5
            # the ref pixel's point in ref camera coordinates
            x = (Kr_inv[0, 0] * u + Kr_inv[0, 1] * v + Kr_inv[0, 2]) * z
            y = (Kr_inv[1, 0] * u + Kr_inv[1, 1] * v + Kr_inv[1, 2]) * z
            w = (Kr_inv[2, 0] * u + Kr_inv[2, 1] * v + Kr_inv[2, 2]) * z
            # into the source
            xs = R[0, 0] * x + R[0, 1] * y + R[0, 2] * w + t[0]
            ys = R[1, 0] * x + R[1, 1] * y + R[1, 2] * w + t[1]
            zs = R[2, 0] * x + R[2, 1] * y + R[2, 2] * w + t[2]
            if zs <= 0:
                continue
            us = (Ks[0, 0] * xs + Ks[0, 1] * ys + Ks[0, 2] * zs) / zs
            vs = (Ks[1, 0] * xs + Ks[1, 1] * ys + Ks[1, 2] * zs) / zs
            ix = int(np.floor(us))
            iy = int(np.floor(vs))
            if ix < 0 or ix >= Ws or iy < 0 or iy >= Hs:
                continue
            back = d_src[iy, ix]
            if back <= 0:
                continue
            if back > zs * (1.0 + max_rel):
                seen_through[i, j] += 1
            # the source pixel's point at its own depth, back into the reference
            uc = ix + 0.5
            vc = iy + 0.5
            x2 = (Ks_inv[0, 0] * uc + Ks_inv[0, 1] * vc + Ks_inv[0, 2]) * back
            y2 = (Ks_inv[1, 0] * uc + Ks_inv[1, 1] * vc + Ks_inv[1, 2]) * back
            w2 = (Ks_inv[2, 0] * uc + Ks_inv[2, 1] * vc + Ks_inv[2, 2]) * back
            xr = Rb[0, 0] * x2 + Rb[0, 1] * y2 + Rb[0, 2] * w2 + tb[0]
            yr = Rb[1, 0] * x2 + Rb[1, 1] * y2 + Rb[1, 2] * w2 + tb[1]
            zr = Rb[2, 0] * x2 + Rb[2, 1] * y2 + Rb[2, 2] * w2 + tb[2]
            if zr <= 0:
                continue
            ur = (Kr[0, 0] * xr + Kr[0, 1] * yr + Kr[0, 2] * zr) / zr
            vr = (Kr[1, 0] * xr + Kr[1, 1] * yr + Kr[1, 2] * zr) / zr
            err = np.sqrt((ur - u) ** 2 + (vr - v) ** 2)
            if err < max_px and abs(zr - z) / z < max_rel:
                count[i, j] += 1
