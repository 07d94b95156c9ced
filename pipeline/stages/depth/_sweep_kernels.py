"""Per-pixel kernels of the plane sweep (numba, serial and GIL-free: the sweep runs several
hypotheses at once on threads). Imported when depth maps are computed, not with the registry.

Pixel conventions as in mvs.py: COLMAP pixel centres at +0.5; arrays (H, W) float32.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def bilinear(src, us, vs):
    """`src` (Hs, Ws) at the point (us, vs) in COLMAP pixel coordinates (centres at +0.5),
    bilinear, the coordinates clamped to the image (OpenCV's BORDER_REPLICATE)."""
    Hs, Ws = src.shape
    # OpenCV pixel coordinates (centres at integers), clamped
    x = min(max(us - 0.5, 0.0), Ws - 1.0)
    y = min(max(vs - 0.5, 0.0), Hs - 1.0)
    x0 = min(int(x), Ws - 2) if Ws > 1 else 0
    y0 = min(int(y), Hs - 2) if Hs > 1 else 0
    fx = x - x0
    fy = y - y0
    x1 = min(x0 + 1, Ws - 1)
    y1 = min(y0 + 1, Hs - 1)
    top = src[y0, x0] * (1.0 - fx) + src[y0, x1] * fx
    bottom = src[y1, x0] * (1.0 - fx) + src[y1, x1] * fx
    return top * (1.0 - fy) + bottom * fy


@njit(cache=True, nogil=True)
def warp_at_inverse_depths(src, A, e, q, out, outside):
    """Sample `src` (Hs, Ws) where each reference pixel's point lands, the point being at
    its own inverse depth q[i, j] (1/m) along the reference ray.

    A (3, 3) = K_s R K_r^-1 and e (3,) = K_s t, with R, t taking reference camera
    coordinates to the source's, so the source pixel is (A x + q e) up to scale for the
    reference pixel x = (j + 0.5, i + 0.5, 1). Bilinear, coordinates clamped to the image
    (OpenCV's BORDER_REPLICATE). outside[i, j] = 1 where the point falls outside the source
    image, behind the source, or q <= 0 (the nearest source pixel is what decides, as the
    sweep's nearest-neighbour warp of ones does).
    """
    H, W = q.shape
    Hs, Ws = src.shape
    for i in range(H):
        v = i + 0.5
        for j in range(W):
            u = j + 0.5
            qi = q[i, j]
            z = A[2, 0] * u + A[2, 1] * v + A[2, 2] + qi * e[2]
            if qi <= 0.0 or z <= 0.0:
                out[i, j] = src[min(max(i, 0), Hs - 1), min(max(j, 0), Ws - 1)]
                outside[i, j] = 1
                continue
            us = (A[0, 0] * u + A[0, 1] * v + A[0, 2] + qi * e[0]) / z
            vs = (A[1, 0] * u + A[1, 1] * v + A[1, 2] + qi * e[1]) / z
            outside[i, j] = 1 if (us < 0.0 or us >= Ws or vs < 0.0 or vs >= Hs) else 0
            out[i, j] = bilinear(src, us, vs)


@njit(cache=True, nogil=True)
def ncc_cost(mu_w, sq_w, cross, mu_r, std_r, outside, out):
    """out = 1 - NCC in [0, 2] from the window means of the warped source (mu_w), of its
    square (sq_w) and of its product with the reference (cross); 2 where outside != 0."""
    H, W = mu_w.shape
    for i in range(H):
        for j in range(W):
            if outside[i, j]:
                out[i, j] = 2.0
                continue
            m = mu_w[i, j]
            var = sq_w[i, j] - m * m
            if var < 0.0:
                var = 0.0
            cov = cross[i, j] - m * mu_r[i, j]
            c = 1.0 - cov / (np.sqrt(var) * std_r[i, j] + np.float32(1e-6))
            out[i, j] = min(max(c, 0.0), 2.0)


@njit(cache=True, nogil=True)
def mean_of_smallest_stack(costs, n, out):
    """out[i, j] = the mean of the n smallest of costs[:, i, j] for costs (S, H, W): the sum
    less the S - n largest, kept per row by branch-free max/min passes (vectorised)."""
    S, H, W = costs.shape
    drop = S - n
    largest = np.empty((max(drop, 1), W), np.float32)  # descending
    total = np.empty(W, np.float32)
    for i in range(H):
        total[:] = 0.0
        largest[:] = -np.inf
        for s in range(S):
            row = costs[s, i]
            for j in range(W):
                x = row[j]
                total[j] += x
                for m in range(drop):
                    t = largest[m, j]
                    largest[m, j] = max(t, x)
                    x = min(t, x)
        for j in range(W):
            acc = total[j]
            for m in range(drop):
                acc -= largest[m, j]
            out[i, j] = acc / np.float32(n)


@njit(cache=True, nogil=True)
def weighted_ncc_cost(ref, guide, src, A, e, us, vs, cand, radius, step, sigma, out):
    """out[b, c] = 1 - NCC in [0, 2] of the (2 radius + 1)^2 window of `ref` (H, W) around
    the pixel (vs[b], us[b]) (integer indices) against `src`, every window pixel at the
    inverse depth cand[b, c] (1/m) along its own ray (a fronto-parallel patch). Each window
    pixel weighs exp(-d / sigma), d its largest channel difference from the centre in
    `guide` (H, W, C) (adaptive support: a window straddling a depth edge counts mostly the
    side its centre lies on). 2 where the centre's point falls outside the source or behind
    it, or the weighted window has no intensity spread. A, e as in warp_at_inverse_depths.
    The window takes every `step`-th pixel; a candidate equal to cand[b, 0] copies its cost."""
    H, W = ref.shape
    Hs, Ws = src.shape
    B, C = cand.shape
    n = 2 * (radius // step) + 1
    wts = np.empty(n * n, np.float32)
    rv = np.empty(n * n, np.float32)
    for b in range(B):
        i0, j0 = vs[b], us[b]
        k = 0
        for di in range(-(radius // step) * step, radius + 1, step):
            ii = min(max(i0 + di, 0), H - 1)
            for dj in range(-(radius // step) * step, radius + 1, step):
                jj = min(max(j0 + dj, 0), W - 1)
                rv[k] = ref[ii, jj]
                d = 0.0
                for ch in range(guide.shape[2]):
                    d = max(d, abs(guide[ii, jj, ch] - guide[i0, j0, ch]))
                wts[k] = np.exp(-d / sigma)
                k += 1
        for c in range(C):
            q = cand[b, c]
            if c > 0 and q == cand[b, 0]:
                out[b, c] = out[b, 0]  # the same hypothesis: no need to score it again
                continue
            zc = A[2, 0] * (j0 + 0.5) + A[2, 1] * (i0 + 0.5) + A[2, 2] + q * e[2]
            if q <= 0.0 or zc <= 0.0:
                out[b, c] = 2.0
                continue
            uc = (A[0, 0] * (j0 + 0.5) + A[0, 1] * (i0 + 0.5) + A[0, 2] + q * e[0]) / zc
            vc = (A[1, 0] * (j0 + 0.5) + A[1, 1] * (i0 + 0.5) + A[1, 2] + q * e[1]) / zc
            if uc < 0.0 or uc >= Ws or vc < 0.0 or vc >= Hs:
                out[b, c] = 2.0
                continue
            sw = 0.0
            sr = 0.0
            ss = 0.0
            srr = 0.0
            sss = 0.0
            srs = 0.0
            k = 0
            for di in range(-(radius // step) * step, radius + 1, step):
                v = i0 + di + 0.5
                for dj in range(-(radius // step) * step, radius + 1, step):
                    u = j0 + dj + 0.5
                    z = A[2, 0] * u + A[2, 1] * v + A[2, 2] + q * e[2]
                    if z <= 0.0:
                        k += 1
                        continue
                    s = bilinear(src, (A[0, 0] * u + A[0, 1] * v + A[0, 2] + q * e[0]) / z,
                                 (A[1, 0] * u + A[1, 1] * v + A[1, 2] + q * e[1]) / z)
                    w = wts[k]
                    r = rv[k]
                    sw += w
                    sr += w * r
                    ss += w * s
                    srr += w * r * r
                    sss += w * s * s
                    srs += w * r * s
                    k += 1
            if sw <= 0.0:
                out[b, c] = 2.0
                continue
            mr = sr / sw
            ms = ss / sw
            var_r = max(srr / sw - mr * mr, 0.0)
            var_s = max(sss / sw - ms * ms, 0.0)
            den = np.sqrt(var_r * var_s)
            if den < 1e-8:
                out[b, c] = 2.0
                continue
            out[b, c] = min(max(1.0 - (srs / sw - mr * ms) / den, 0.0), 2.0)
