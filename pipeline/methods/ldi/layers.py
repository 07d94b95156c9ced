"""The layer-merging kernel of the ldi stage (numba; kept out of the stage module so that
importing the stage registry does not import numba)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def merge_layers(pix, z, color, weight, order, n_pixels, tol, max_layers, min_support):
    """Samples visited in `order` (N,) int64, which sorts them by pixel, then z -> layers.
    pix (N,) int64, z (N,), color (N, 3), weight (N,). Returns offsets (n_pixels + 1,),
    depth (M,), color (M, 3), support (M,). The order, not sorted copies: a reference of a
    large capture gathers tens of millions of samples."""
    n = pix.shape[0]
    out_d = np.empty(n, np.float32)
    out_c = np.empty((n, 3), np.float32)
    out_w = np.empty(n, np.float32)
    counts = np.zeros(n_pixels + 1, np.int64)
    m = 0
    i = 0
    while i < n:
        p = pix[order[i]]
        j = i
        kept = 0
        while j < n and pix[order[j]] == p:
            # one layer: samples within tol of its front sample
            front = z[order[j]]
            sw = 0.0
            sz = 0.0
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            while j < n and pix[order[j]] == p and z[order[j]] <= front * (1.0 + tol):
                k = order[j]
                w = weight[k]
                sw += w
                sz += w * z[k]
                s0 += w * color[k, 0]
                s1 += w * color[k, 1]
                s2 += w * color[k, 2]
                j += 1
            if kept < max_layers and sw >= min_support and sw > 0:
                out_d[m] = sz / sw
                out_c[m, 0] = s0 / sw
                out_c[m, 1] = s1 / sw
                out_c[m, 2] = s2 / sw
                out_w[m] = sw
                m += 1
                kept += 1
        counts[p + 1] = kept
        i = j
    return np.cumsum(counts), out_d[:m], out_c[:m], out_w[:m]
