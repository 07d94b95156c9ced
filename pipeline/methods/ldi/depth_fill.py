"""Filling the pixels of an image that have no depth, from those that do.

The fill is harmonic in inverse depth: the unknown pixels solve Laplace's equation with
the known pixels as fixed values and no flux across the image border. A plane's inverse
depth is an affine function of the pixel coordinates, and an affine function is harmonic,
so a hole in a plane seen with depth all around it is filled with that plane exactly; by
the maximum principle every filled value lies between the smallest and the largest known
one, so the fill never goes behind the camera or beyond the farthest known surface.
"""

from __future__ import annotations

import numpy as np


def harmonic_fill(values: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(H, W) float `values`, trusted where `known` (H, W) bool -> (H, W) float64 with the
    unknown pixels filled harmonically (5-point Laplacian, Neumann border). With no known
    pixel at all, zeros."""
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    values = np.asarray(values, np.float64)
    known = np.asarray(known, bool)
    out = np.where(known, values, 0.0)
    if known.all() or not known.any():
        return out
    h, w = known.shape
    unknown = ~known
    index = np.full((h, w), -1, np.int64)
    index[unknown] = np.arange(int(unknown.sum()))
    n = int(unknown.sum())
    rows, cols, data = [], [], []
    rhs = np.zeros(n)
    degree = np.zeros(n)
    ui, uj = np.nonzero(unknown)
    me = index[ui, uj]
    for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        ni, nj = ui + di, uj + dj
        inside = (ni >= 0) & (ni < h) & (nj >= 0) & (nj < w)
        a, ni, nj = me[inside], ni[inside], nj[inside]
        degree[a] += 1  # a neighbour across the border adds nothing: no flux
        nb_known = known[ni, nj]
        rhs[a[nb_known]] += values[ni[nb_known], nj[nb_known]]
        rows.append(a[~nb_known])
        cols.append(index[ni[~nb_known], nj[~nb_known]])
        data.append(np.full(int((~nb_known).sum()), -1.0))
    # every unknown 4-connected region borders a known pixel (it is not the whole image),
    # so A is non-singular
    A = sp.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    x = spsolve((A + sp.diags(degree)).tocsc(), rhs)
    out[ui, uj] = x
    return out
