"""Filling the pixels of an image that have no depth, from those that do.

The fill is a thin plate in inverse depth: the unknown pixels minimise the sum of squared
second differences of the image (the discrete thin-plate energy, u_xx^2 + 2 u_xy^2 +
u_yy^2), the known pixels fixed, plus MEMBRANE times the sum of squared first
differences. A plane's inverse depth is an affine function of the pixel coordinates, whose
second differences vanish, so a hole in a plane is filled with that plane, also where it
reaches the image border, and a surface that slopes into a hole keeps its slope instead of
flattening towards the mean of the hole's rim (as a harmonic fill, Laplace's equation,
does). The membrane term makes the system definite where the known pixels around a hole
do not pin a plane (a single known pixel, a line of them). A thin plate can overshoot its
rim, so the fill is clipped to the known values' range: it never goes behind the camera
or beyond the farthest known surface.

The plate is solved on blocks of BLOCK x BLOCK pixels and interpolated bilinearly to the
unknown pixels: the sparse solve's time grows faster than the unknowns' count, and the
fill is smooth. A block is known where all its pixels are, at their mean, so that a plane
stays exact (where no block is wholly known, where any of its pixels is).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

MEMBRANE = 1e-4  # weight of the first differences against the second
BLOCK = 2  # pixels a side of the blocks the plate is solved on


def _difference_rows(h: int, w: int, stencils) -> "scipy.sparse.csr_matrix":
    """Sparse (M, H*W): one row for every placement inside the (H, W) image of every
    stencil, a list of (di, dj, coefficient) offsets from its top-left pixel."""
    import scipy.sparse as sp

    index = np.arange(h * w).reshape(h, w)
    rows, cols, vals = [], [], []
    count = 0
    for stencil in stencils:
        reach_i = max(s[0] for s in stencil)
        reach_j = max(s[1] for s in stencil)
        base = index[: max(0, h - reach_i), : max(0, w - reach_j)].ravel()
        placed = np.arange(count, count + len(base))
        for di, dj, coef in stencil:
            rows.append(placed)
            cols.append(base + di * w + dj)
            vals.append(np.full(len(base), coef))
        count += len(base)
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(count, h * w))


def thin_plate_fill(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(H, W) float `values`, trusted where `known` (H, W) bool -> (H, W) float64 with the
    unknown pixels filled by the thin plate (module docstring), clipped to the known
    values' range. With no known pixel at all, zeros."""
    from scipy.ndimage import map_coordinates

    values = np.asarray(values, np.float64)
    known = np.asarray(known, bool)
    out = np.where(known, values, 0.0)
    if known.all() or not known.any():
        return out
    h, w = known.shape
    bh, bw = -(-h // BLOCK), -(-w // BLOCK)
    pad = ((0, bh * BLOCK - h), (0, bw * BLOCK - w))
    count = np.pad(known, pad).reshape(bh, BLOCK, bw, BLOCK).sum(axis=(1, 3))
    total = np.pad(out, pad).reshape(bh, BLOCK, bw, BLOCK).sum(axis=(1, 3))
    block_known = count == BLOCK * BLOCK
    if not block_known.any():
        block_known = count > 0
    plate = solve_thin_plate(np.where(block_known, total / np.maximum(count, 1), 0.0), block_known)
    # pixel centres in block coordinates (block centres at integers)
    i, j = np.nonzero(~known)
    at = [(i + 0.5) / BLOCK - 0.5, (j + 0.5) / BLOCK - 0.5]
    fill = map_coordinates(plate, at, order=1, mode="nearest")
    out[i, j] = np.clip(fill, values[known].min(), values[known].max())
    return out


def solve_thin_plate(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(H, W) `values` fixed where `known` (H, W) bool (at least one) -> (H, W) float64
    whose unknown pixels minimise the thin-plate plus membrane energy (unclipped)."""
    from scipy.sparse.linalg import spsolve

    if known.all():
        return np.asarray(values, np.float64)
    normal = _energy_normal_matrix(*known.shape)
    unknown = ~known.ravel()
    # the energy is |D u|^2 over all pixels u; with the known ones fixed its minimum solves
    # (D_U^T D_U) u_U = -(D_U^T D_K) u_K, both blocks of the one matrix D^T D. Every
    # unknown 4-connected region borders a known pixel (not all are unknown), so the
    # membrane term alone makes the system definite
    rows = normal[unknown]
    out = np.where(known, values, 0.0)
    out.ravel()[unknown] = spsolve(rows[:, unknown].tocsc(), -(rows[:, ~unknown] @ values.ravel()[~unknown]))
    return out


@lru_cache(maxsize=4)
def _energy_normal_matrix(h: int, w: int) -> "scipy.sparse.csr_matrix":
    """Sparse (H*W, H*W) D^T D of the thin-plate plus membrane energy |D u|^2 over an
    (H, W) image: the same for every image of that size (the references share theirs)."""
    import scipy.sparse as sp

    mixed = np.sqrt(2.0)  # the mixed difference counts twice in the energy
    second = _difference_rows(h, w, [
        [(0, 0, 1.0), (0, 1, -2.0), (0, 2, 1.0)],
        [(0, 0, 1.0), (1, 0, -2.0), (2, 0, 1.0)],
        [(0, 0, mixed), (0, 1, -mixed), (1, 0, -mixed), (1, 1, mixed)],
    ])
    first = _difference_rows(h, w, [[(0, 0, -1.0), (0, 1, 1.0)], [(0, 0, -1.0), (1, 0, 1.0)]])
    D = sp.vstack([second, np.sqrt(MEMBRANE) * first]).tocsr()
    return (D.T @ D).tocsr()
