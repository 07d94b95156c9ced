"""accumulate_view of warp_kernel.py in numpy and cv2.remap: the same arithmetic one
whole-image array at a time (for the tests; cv2.remap rounds the sample positions to
1/32 px)."""

from __future__ import annotations

import cv2
import numpy as np


def accumulate_view(image, hom, a_row, delta, weight, feather_px, acc, wsum, dsum, cover) -> None:
    """See warp_kernel.accumulate_view: the same arguments, the buffers updated in place."""
    height, width = wsum.shape
    u, v = np.meshgrid(np.arange(width, dtype=np.float64) + 0.5, np.arange(height, dtype=np.float64) + 0.5)
    # in front of the target camera (a > 0) and of the photo's (homogeneous w > 0)
    a = a_row[0] * u + a_row[1] * v + a_row[2]
    wz = hom[2, 0] * u + hom[2, 1] * v + hom[2, 2]
    front = (a > 1e-9) & (wz > 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        xs = (hom[0, 0] * u + hom[0, 1] * v + hom[0, 2]) / wz
        ys = (hom[1, 0] * u + hom[1, 1] * v + hom[1, 2]) / wz
    sh, sw = image.shape[:2]
    edge = np.where(front, np.minimum(np.minimum(xs, sw - xs), np.minimum(ys, sh - ys)), -1.0)
    feather = np.clip(edge / feather_px, 0.0, 1.0)
    # cv2.remap samples at integer positions; COLMAP's pixel centres are at +0.5
    map_x = np.where(front, xs - 0.5, -1).astype(np.float32)
    map_y = np.where(front, ys - 0.5, -1).astype(np.float32)
    warped = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    wi = (weight * feather).astype(np.float32)
    acc += wi[..., None] * warped
    wsum += wi
    with np.errstate(divide="ignore", invalid="ignore"):
        dsum += wi * np.where(front, delta / a, 0.0).astype(np.float32)
    np.maximum(cover, np.clip(edge, 0.0, 1.0).astype(np.float32), out=cover)
