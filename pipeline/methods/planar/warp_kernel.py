"""One photo warped through its plane into a target camera and added to the blend: the
per-pixel work of PlanarRenderer as one fused numba pass (warp_reference.py holds the
same arithmetic in numpy and cv2.remap, for the tests)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(cache=True, parallel=True)
def accumulate_view(image, hom, a_row, delta, weight, feather_px, acc, wsum, dsum, cover):
    """Add one photo to the blend buffers of a (H, W) target, in place.

    image (h, w, 3) float32, the photo; hom (3, 3) float64 taking target pixels to photo
    pixels (COLMAP convention: pixel centres at +0.5) through the plane; a_row (3,): the
    plane's n . K^-1 in the target, so that a pixel's ray meets the plane at depth
    delta / (a_row . (x, y, 1)); weight, the photo's blend weight; feather_px, the distance
    from the photo's border over which its weight ramps from 0 to 1.
    acc (H, W, 3), wsum, dsum, cover (H, W), all float32: the weighted colour, weight and
    depth sums, and the coverage (the largest one-pixel border ramp of any photo).
    Target pixels whose ray meets the plane behind either camera get nothing; the photo
    is sampled bilinearly with its border pixels repeated beyond it."""
    height, width = wsum.shape
    sh, sw = image.shape[0], image.shape[1]
    for y in prange(height):
        v = y + 0.5
        for x in range(width):
            u = x + 0.5
            a = a_row[0] * u + a_row[1] * v + a_row[2]
            wz = hom[2, 0] * u + hom[2, 1] * v + hom[2, 2]
            if not (a > 1e-9 and wz > 1e-9):
                continue
            xs = (hom[0, 0] * u + hom[0, 1] * v + hom[0, 2]) / wz
            ys = (hom[1, 0] * u + hom[1, 1] * v + hom[1, 2]) / wz
            edge = min(min(xs, sw - xs), min(ys, sh - ys))
            if not edge > 0:
                continue
            wi = np.float32(weight * min(edge / feather_px, 1.0))
            # bilinear at (xs - 0.5, ys - 0.5) in array coordinates, the border repeated
            px, py = xs - 0.5, ys - 0.5
            x0, y0 = int(np.floor(px)), int(np.floor(py))
            fx, fy = px - x0, py - y0
            xa, xb = min(max(x0, 0), sw - 1), min(max(x0 + 1, 0), sw - 1)
            ya, yb = min(max(y0, 0), sh - 1), min(max(y0 + 1, 0), sh - 1)
            for c in range(3):
                top = image[ya, xa, c] * (1 - fx) + image[ya, xb, c] * fx
                bottom = image[yb, xa, c] * (1 - fx) + image[yb, xb, c] * fx
                acc[y, x, c] += wi * np.float32(top * (1 - fy) + bottom * fy)
            wsum[y, x] += wi
            dsum[y, x] += wi * np.float32(delta / a)
            cover[y, x] = max(cover[y, x], np.float32(min(edge, 1.0)))
