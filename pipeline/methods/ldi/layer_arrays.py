"""The edits the ldi stage makes to one reference's layers after merge_layers.

A reference's layers are flat arrays (Layers): offsets (H*W + 1,) int64, pixel p's layers
being entries offsets[p]:offsets[p+1], front to back; depth (M,) z in scene units; color
(M, 3) float in [0, 1]; support (M,) the summed cosine weights of the samples merged into
each layer, 0 for a layer the stage inferred rather than observed.
"""

from __future__ import annotations

import numpy as np

from ...geometry.camera import Camera

Layers = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # offsets, depth, color, support

MIN_ANCHOR_SHARE = 0.0005  # share of the image an island of depth (confirmed or not) needs to pin the fill
FLOATER_GAP = 0.1  # relative inverse-depth gap from the fill that makes a small island a floater


def layer_pixels(offsets: np.ndarray) -> np.ndarray:
    """(M,) int64: the pixel each layer entry belongs to."""
    return np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))


def front_samples(offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H*W,) bool: the pixel has a layer, and (C,) int64: the entry of each such pixel's
    front layer, in pixel order."""
    covered = np.diff(offsets) > 0
    return covered, offsets[:-1][covered]


def kept_layers(layers: Layers, keep: np.ndarray) -> Layers:
    """The layers whose entries keep (M,) bool marks, in the same order per pixel."""
    offsets, depth, color, support = layers
    counts = np.bincount(layer_pixels(offsets)[keep], minlength=len(offsets) - 1)
    new_offsets = np.concatenate([[0], np.cumsum(counts)]).astype(offsets.dtype)
    return new_offsets, depth[keep], color[keep], support[keep]


def with_inferred_fronts(layers: Layers, empty: np.ndarray, depth: np.ndarray, color: np.ndarray) -> Layers:
    """The layers with one inferred layer (support 0) added at each pixel that empty (H*W,)
    bool marks, which has none: depth (E,) and color (E, 3) for those pixels in order."""
    offsets, d, c, s = layers
    pixel = layer_pixels(offsets)
    new_offsets = np.concatenate([[0], np.cumsum(np.diff(offsets) + empty)]).astype(offsets.dtype)
    old_pos = new_offsets[pixel] + np.arange(len(d)) - offsets[pixel]
    new_pos = new_offsets[:-1][empty]
    m = int(new_offsets[-1])
    d2, c2, s2 = np.empty(m, d.dtype), np.empty((m, 3), c.dtype), np.empty(m, s.dtype)
    d2[old_pos], c2[old_pos], s2[old_pos] = d, c, s
    d2[new_pos], c2[new_pos], s2[new_pos] = depth, color, 0.0
    return new_offsets, d2, c2, s2


def without_seen_through(ref: Camera, layers: Layers, witnesses: list[tuple[Camera, np.ndarray]], ratio: float, tol: float) -> Layers:
    """The layers of reference `ref` less those that more of the views witnesses =
    [(camera, z-depth (h, w), 0 = none)] see through (a surface more than tol, relative,
    beyond the layer's point) than ratio times their support."""
    from .samples import count_seen_through  # numba: imported when an LDI is built

    offsets, depth, _, support = layers
    through = np.zeros(len(depth))
    k_ref_inv = np.linalg.inv(ref.K)
    for cam, dmap in witnesses:
        count_seen_through(offsets, depth, ref.width, k_ref_inv, ref.R, ref.t, dmap, cam.K, cam.R, cam.t, tol, through)
    return kept_layers(layers, through <= ratio * support)


def in_large_islands(mask: np.ndarray, min_pixels: float) -> np.ndarray:
    """(H, W) bool: the pixels of `mask` (H, W) bool whose 8-connected island holds at
    least `min_pixels` pixels."""
    from scipy.ndimage import label

    islands, count = label(mask, structure=np.ones((3, 3)))
    large = np.bincount(islands.ravel(), minlength=count + 1) >= min_pixels
    large[0] = False  # the background of the labelling
    return large[islands]


def complete_front_layer(layers: Layers, rgb: np.ndarray, weak: np.ndarray | None = None) -> Layers:
    """Give each pixel of the reference without a layer one front layer: colour from the
    reference photo rgb (H, W, 3) float, depth filled in inverse depth by a thin plate
    (depth_fill.py) from the covered pixels' front layers, support 0. The original layers
    stay as they are, except those of floaters: pixels of a small island of depth (under
    MIN_ANCHOR_SHARE of the image) whose front depth is off the filled surface by more
    than FLOATER_GAP, which get an inferred layer instead. weak (H, W): the reference's
    unconfirmed depths (0 = none); where given, its islands of at least MIN_ANCHOR_SHARE
    of the image are kept by the fill as they are."""
    from .depth_fill import thin_plate_fill

    offsets, depth, _, _ = layers
    h, w = rgb.shape[:2]
    covered, front = front_samples(offsets)
    if covered.all() or not covered.any():
        return layers
    inv = np.zeros(h * w)
    inv[covered] = 1.0 / depth[front]
    # small islands of depth are mostly floaters (a wrong depth that passed the filters):
    # not trusted to pin the fill
    anchor = in_large_islands(covered.reshape(h, w), MIN_ANCHOR_SHARE * h * w).ravel()
    if not anchor.any():
        anchor = covered
    if weak is not None:
        # the reference's own depths that too few views confirm to be samples still beat
        # an interpolation where it has nothing else
        known_weak = in_large_islands((~covered & (weak.ravel() > 0)).reshape(h, w), MIN_ANCHOR_SHARE * h * w).ravel()
        inv[known_weak] = 1.0 / weak.ravel()[known_weak]
        anchor = anchor | known_weak
    filled = thin_plate_fill(inv.reshape(h, w), anchor.reshape(h, w)).ravel()
    # an island that also disagrees with the surface filled around it is a floater: its
    # layers are replaced by an inferred one
    floater = covered & ~anchor & (np.abs(inv - filled) > FLOATER_GAP * filled)
    layers = kept_layers(layers, ~floater[layer_pixels(offsets)])
    fill = ~covered | floater
    return with_inferred_fronts(layers, fill, 1.0 / filled[fill], rgb.reshape(-1, 3)[fill])


def front_colour_from_photo(offsets: np.ndarray, color: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """color (M, 3) with each covered pixel's front layer set to the reference photo's
    colour rgb (H, W, 3) at that pixel."""
    covered, front = front_samples(offsets)
    out = color.copy()
    out[front] = rgb.reshape(-1, 3)[covered]
    return out
