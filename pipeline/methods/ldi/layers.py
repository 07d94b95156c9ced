"""The layer-merging kernel of the ldi stage (numba; kept out of the stage module so that
importing the stage registry does not import numba)."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def merge_layers(pix, z, color, weight, n_pixels, tol, max_layers, min_support):
    """Samples sorted by (pixel, z) -> layers. pix (N,) int64, z (N,), color (N, 3),
    weight (N,). Returns offsets (n_pixels + 1,), depth (M,), color (M, 3), support (M,)."""
    n = pix.shape[0]
    out_d = np.empty(n, np.float32)
    out_c = np.empty((n, 3), np.float32)
    out_w = np.empty(n, np.float32)
    counts = np.zeros(n_pixels + 1, np.int64)
    m = 0
    i = 0
    while i < n:
        p = pix[i]
        j = i
        kept = 0
        while j < n and pix[j] == p:
            # one layer: samples within tol of its front sample
            front = z[j]
            sw = 0.0
            sz = 0.0
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            while j < n and pix[j] == p and z[j] <= front * (1.0 + tol):
                w = weight[j]
                sw += w
                sz += w * z[j]
                s0 += w * color[j, 0]
                s1 += w * color[j, 1]
                s2 += w * color[j, 2]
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
