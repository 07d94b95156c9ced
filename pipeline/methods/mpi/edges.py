"""A surface's depth jumps moved onto the reference photo's edges.

The surface an MPI is seeded with (the fused mesh ray-cast, or a stereo depth map) puts
an object's outline a few pixels from where the photo shows it: the fused mesh rounds
corners and swells or thins narrow parts, the stereo maps stop short of outlines or run
past them. Seeded there, the foreground's colour lands on the background's plane along
the outline (or the background's on the foreground's), which the short fit does not
undo, and every other view shows it as a fringe. Near a jump in the surface's depth each
pixel takes instead the weighted median of the inverse depths around it, each weighted
by how alike its colour is in the reference photo (Zhang et al. 2014, "100+ Times Faster
Weighted Median Filter", cv2.ximgproc): the jump moves to where the photo's colour
changes, and the surface elsewhere is left as it was.
"""

from __future__ import annotations

import numpy as np

JUMP = 0.05
"""Relative change in depth between neighbouring pixels that makes a jump."""
SIGMA = 25.5
"""Colour distance (RGB, 0-255) over which a neighbour's weight falls: exp(-d^2 / 2 SIGMA^2)."""


def depth_jumps(depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels on either side of a step of more than JUMP in log z-depth
    between vertical or horizontal neighbours (0 = unknown: the border of a hole is no
    jump)."""
    known = depth > 0
    log = np.log(np.where(known, depth, 1.0))
    jump = np.zeros(depth.shape, bool)
    for axis in (0, 1):
        step = np.abs(np.diff(log, axis=axis)) > JUMP
        step &= np.diff(known.astype(np.int8), axis=axis) == 0
        step &= np.take(known, range(1, depth.shape[axis]), axis=axis)
        if axis == 0:
            jump[1:] |= step
            jump[:-1] |= step
        else:
            jump[:, 1:] |= step
            jump[:, :-1] |= step
    return jump


def snap_to_photo_edges(depth: np.ndarray, photo: np.ndarray, seen: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) float32 z-depth `depth` (0 = unknown) with its jumps moved onto the edges of
    `photo` (H, W, 3) float RGB in [0, 1] on the same pixels, where `seen` (H, W) bool (the
    pixels the photo covers): each known, seen pixel within radius - 2 px of a jump (near
    enough that its window holds pixels of both sides) takes the weighted median of the
    inverse depths of the known, seen pixels within `radius` px (a square window), weighted
    by colour likeness (SIGMA); radius 0: `depth` as it is. The median is taken of inverse
    depth, in which the MPI's planes are uniform (the filter works on binned values)."""
    import cv2
    from scipy.ndimage import binary_dilation

    if radius <= 0:
        return depth
    use = (depth > 0) & seen
    near = binary_dilation(depth_jumps(depth), iterations=max(1, radius - 2)) & use
    if not near.any():
        return depth
    inv = np.where(use, 1.0 / np.where(use, depth, 1.0), 0.0).astype(np.float32)
    guide = np.round(np.clip(photo, 0, 1) * 255).astype(np.uint8)
    median = cv2.ximgproc.weightedMedianFilter(guide, inv, radius, sigma=SIGMA, weightType=cv2.ximgproc.WMF_EXP,
                                               mask=use.astype(np.uint8))
    out = depth.astype(np.float32, copy=True)
    take = near & (median > 0)
    out[take] = 1.0 / median[take]
    return out
