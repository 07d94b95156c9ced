"""CPU kernels of the Gaussian rasterizer (numba, parallel over 16x16 pixel tiles).

The tile binning used by every CPU path, and the compositing kernels' fallback: the
vectorized C++ kernels of raster_cpp.py (same inputs and outputs, faster: numba does not
vectorize exp()) are used wherever a C++ compiler builds them.

Conventions (as gsplat and the Inria code): pixel (row i, column j) is evaluated at
(u, v) = (j + 0.5, i + 0.5); ``conic`` = (a, b, c) is the inverse of the 2D covariance
[[a, b], [b, c]]; a Gaussian affects the pixels whose centres lie in its bounding box
(half-sizes `extents`, from projection.py) and is listed in the tiles they are in.
Per pixel, front to back: sigma = 0.5 (a dx^2 + c dy^2) + b dx dy with d = mean - pixel,
alpha = min(0.99, opacity exp(-sigma)), skipped below 1/255; compositing stops before
the Gaussian that would take the transmittance below 1e-4.

The kernels are written over whatever float type they get: float32 in training, float64
in the gradient tests. Gradients are written per tile-list entry (no two threads touch
the same entry) and then summed per Gaussian.
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

TILE = 16
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4


@njit(cache=True)
def bin_tiles(means2d, extents, order, tiles_x, tiles_y):
    """Tile lists, each sorted front to back.

    means2d (N, 2) pixels; extents (N, 2) int half-sizes of the bounding box in pixels
    (0 = culled); order (N,) Gaussian indices sorted by depth. Returns offsets
    (tiles_x * tiles_y + 1,) int64 and ids (M,) int32: tile t holds ids[offsets[t]:offsets[t+1]].
    """
    n_tiles = tiles_x * tiles_y
    counts = np.zeros(n_tiles + 1, np.int64)
    rects = np.zeros((order.shape[0], 4), np.int64)
    for k in range(order.shape[0]):
        g = order[k]
        ex, ey = extents[g, 0], extents[g, 1]
        if ex <= 0 or ey <= 0:
            rects[k, 0] = 0
            rects[k, 1] = 0
            rects[k, 2] = 0
            rects[k, 3] = 0
            continue
        # Tiles holding a pixel centre of the box (same rule as _pixel_rect).
        x0 = max(0, int(np.ceil(means2d[g, 0] - ex - 0.5)) // TILE)
        x1 = min(tiles_x, int(np.floor(means2d[g, 0] + ex - 0.5)) // TILE + 1)
        y0 = max(0, int(np.ceil(means2d[g, 1] - ey - 0.5)) // TILE)
        y1 = min(tiles_y, int(np.floor(means2d[g, 1] + ey - 0.5)) // TILE + 1)
        if x1 <= x0 or y1 <= y0:
            x0 = x1 = y0 = y1 = 0
        rects[k, 0] = x0
        rects[k, 1] = x1
        rects[k, 2] = y0
        rects[k, 3] = y1
        for ty in range(y0, y1):
            for tx in range(x0, x1):
                counts[ty * tiles_x + tx + 1] += 1
    offsets = np.cumsum(counts)
    fill = offsets[:-1].copy()
    ids = np.empty(offsets[-1], np.int32)
    for k in range(order.shape[0]):
        for ty in range(rects[k, 2], rects[k, 3]):
            for tx in range(rects[k, 0], rects[k, 1]):
                t = ty * tiles_x + tx
                ids[fill[t]] = order[k]
                fill[t] += 1
    return offsets, ids


def tile_order(offsets: np.ndarray) -> np.ndarray:
    """(n_tiles,) int64 order in which these kernels walk the tiles of `offsets`:
    interleaved, so that the contiguous block of a prange that each thread gets holds tiles
    from all over the image (neighbouring tiles cost alike)."""
    n_tiles = offsets.shape[0] - 1
    t = max(1, numba.get_num_threads())
    return np.concatenate([np.arange(r, n_tiles, t) for r in range(t)]).astype(np.int64)


@njit(inline="always")
def _pixel_rect(mx, my, ex, ey, tx, ty):
    """Pixels of tile (tx, ty), as in-tile [x_lo, x_hi) x [y_lo, y_hi), whose centres lie
    within the Gaussian's box |u - mx| <= ex, |v - my| <= ey."""
    x_lo = max(0, int(np.ceil(mx - ex - 0.5)) - tx * TILE)
    x_hi = min(TILE, int(np.floor(mx + ex - 0.5)) + 1 - tx * TILE)
    y_lo = max(0, int(np.ceil(my - ey - 0.5)) - ty * TILE)
    y_hi = min(TILE, int(np.floor(my + ey - 0.5)) + 1 - ty * TILE)
    return x_lo, x_hi, y_lo, y_hi


@njit(inline="always")
def _alpha(mx, my, ca, cb, cc, op, u, v, sig_max, half, zero, a_max, a_min):
    """alpha of one Gaussian at the pixel centre (u, v), with exp(-sigma) and d = mean -
    pixel; alpha = zero where the pixel is skipped (sigma < 0, or alpha < 1/255). The one
    definition the forward and backward kernels share, so they skip the same pixels."""
    dx = mx - u
    dy = my - v
    sigma = half * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    if sigma < 0 or sigma > sig_max:  # sigma > log(255 opacity): alpha < 1/255 without exp()
        return zero, zero, dx, dy
    gauss = np.exp(-sigma)
    alpha = min(a_max, op * gauss)
    if alpha < a_min:
        return zero, zero, dx, dy
    return alpha, gauss, dx, dy


@njit(parallel=True, fastmath=True, cache=True)
def forward(means2d, conics, colors, opacities, depths, extents, background, offsets, ids, order, width, height, tiles_x):
    """Composite every pixel. depths (N,) camera z of the Gaussians. Returns image
    (H, W, 3), final transmittance (H, W), `last` (H, W) int64: one past the last tile-list
    entry the pixel used, and the alpha-weighted depth sum (H, W) (divide by 1 - T for the
    expected depth; not differentiated)."""
    dt = means2d.dtype
    # Constants of the array's float type, so that float32 inputs are computed in float32
    # (expf, not exp): a bare 0.5 would promote every expression to float64.
    half, one, zero = dt.type(0.5), dt.type(1.0), dt.type(0.0)
    a_max, a_min, t_min = dt.type(ALPHA_MAX), dt.type(ALPHA_MIN), dt.type(T_MIN)
    image = np.empty((height, width, 3), dt)
    t_final = np.empty((height, width), dt)
    last = np.empty((height, width), np.int64)
    depth_sum = np.empty((height, width), dt)
    n_tiles = offsets.shape[0] - 1
    for k in prange(n_tiles):
        tile = order[k]
        ty, tx = tile // tiles_x, tile % tiles_x
        npx = TILE * TILE
        T = np.ones(npx, dt)
        acc = np.zeros((npx, 3), dt)
        acc_z = np.zeros(npx, dt)
        end = np.full(npx, offsets[tile], np.int64)
        done = np.zeros(npx, np.bool_)
        pu = np.empty(npx, dt)
        pv = np.empty(npx, dt)
        n_active = 0
        for p in range(npx):
            x = tx * TILE + p % TILE
            y = ty * TILE + p // TILE
            pu[p] = x + half
            pv[p] = y + half
            if x >= width or y >= height:
                done[p] = True
            else:
                n_active += 1
        for e in range(offsets[tile], offsets[tile + 1]):
            if n_active == 0:
                break
            g = ids[e]
            mx, my = means2d[g, 0], means2d[g, 1]
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            op = opacities[g]
            cr, cg, cbl = colors[g, 0], colors[g, 1], colors[g, 2]
            gz = depths[g]
            sig_max = np.log(op / a_min) if op > 0 else -one
            x_lo, x_hi, y_lo, y_hi = _pixel_rect(mx, my, extents[g, 0], extents[g, 1], tx, ty)
            for py in range(y_lo, y_hi):
                for px in range(x_lo, x_hi):
                    p = py * TILE + px
                    if done[p]:
                        continue
                    alpha, _, _, _ = _alpha(mx, my, ca, cb, cc, op, pu[p], pv[p], sig_max, half, zero, a_max, a_min)
                    if alpha == zero:
                        continue
                    t_next = T[p] * (one - alpha)
                    if t_next < t_min:
                        done[p] = True
                        n_active -= 1
                        continue
                    w = alpha * T[p]
                    acc[p, 0] += w * cr
                    acc[p, 1] += w * cg
                    acc[p, 2] += w * cbl
                    acc_z[p] += w * gz
                    T[p] = t_next
                    end[p] = e + 1
        for p in range(npx):
            x = tx * TILE + p % TILE
            y = ty * TILE + p // TILE
            if x < width and y < height:
                for ch in range(3):
                    image[y, x, ch] = acc[p, ch] + T[p] * background[ch]
                t_final[y, x] = T[p]
                last[y, x] = end[p]
                depth_sum[y, x] = acc_z[p]
    return image, t_final, last, depth_sum


@njit(parallel=True, fastmath=True, cache=True)
def backward(means2d, conics, colors, opacities, extents, background, offsets, ids, order, width, height, tiles_x,
             t_final, last, v_image, v_alpha):
    """Gradients of a loss given v_image (H, W, 3) = dL/dimage and v_alpha (H, W) =
    dL/d(1 - t_final). Returns per-Gaussian v_means2d (N, 2), v_conics (N, 3),
    v_colors (N, 3), v_opacities (N,)."""
    dt = means2d.dtype
    half, one, zero, a_max, a_min = dt.type(0.5), dt.type(1.0), dt.type(0.0), dt.type(ALPHA_MAX), dt.type(ALPHA_MIN)
    m = ids.shape[0]
    e_mean = np.zeros((m, 2), dt)
    e_conic = np.zeros((m, 3), dt)
    e_color = np.zeros((m, 3), dt)
    e_opac = np.zeros(m, dt)
    n_tiles = offsets.shape[0] - 1
    for k in prange(n_tiles):
        tile = order[k]
        start, stop = offsets[tile], offsets[tile + 1]
        if stop == start:
            continue
        ty, tx = tile // tiles_x, tile % tiles_x
        npx = TILE * TILE
        T = np.ones(npx, dt)
        S = np.zeros((npx, 3), dt)  # colour composited behind the current entry (weights alpha_j T_j)
        tf = np.zeros(npx, dt)
        end = np.full(npx, start, np.int64)
        gC = np.zeros((npx, 3), dt)
        gA = np.zeros(npx, dt)
        pu = np.empty(npx, dt)
        pv = np.empty(npx, dt)
        max_end = start
        for p in range(npx):
            x = tx * TILE + p % TILE
            y = ty * TILE + p // TILE
            pu[p] = x + half
            pv[p] = y + half
            if x < width and y < height:
                T[p] = t_final[y, x]
                tf[p] = t_final[y, x]
                end[p] = last[y, x]
                for ch in range(3):
                    gC[p, ch] = v_image[y, x, ch]
                gA[p] = v_alpha[y, x]
                if end[p] > max_end:
                    max_end = end[p]
        for e in range(max_end - 1, start - 1, -1):
            g = ids[e]
            mx, my = means2d[g, 0], means2d[g, 1]
            ca, cb, cc = conics[g, 0], conics[g, 1], conics[g, 2]
            op = opacities[g]
            cr, cg, cbl = colors[g, 0], colors[g, 1], colors[g, 2]
            g_mx = zero
            g_my = zero
            g_a = zero
            g_b = zero
            g_c = zero
            g_r = zero
            g_g = zero
            g_bl = zero
            g_o = zero
            sig_max = np.log(op / a_min) if op > 0 else -one
            x_lo, x_hi, y_lo, y_hi = _pixel_rect(mx, my, extents[g, 0], extents[g, 1], tx, ty)
            for py in range(y_lo, y_hi):
                for px in range(x_lo, x_hi):
                    p = py * TILE + px
                    if e >= end[p]:
                        continue
                    alpha, gauss, dx, dy = _alpha(mx, my, ca, cb, cc, op, pu[p], pv[p], sig_max, half, zero, a_max, a_min)
                    if alpha == zero:
                        continue
                    raw = op * gauss
                    ra = one / (one - alpha)
                    Ti = T[p] * ra  # transmittance in front of this Gaussian
                    w = alpha * Ti
                    g_r += w * gC[p, 0]
                    g_g += w * gC[p, 1]
                    g_bl += w * gC[p, 2]
                    dC0 = Ti * cr - (S[p, 0] + tf[p] * background[0]) * ra
                    dC1 = Ti * cg - (S[p, 1] + tf[p] * background[1]) * ra
                    dC2 = Ti * cbl - (S[p, 2] + tf[p] * background[2]) * ra
                    v_al = gC[p, 0] * dC0 + gC[p, 1] * dC1 + gC[p, 2] * dC2 + gA[p] * tf[p] * ra
                    S[p, 0] += w * cr
                    S[p, 1] += w * cg
                    S[p, 2] += w * cbl
                    T[p] = Ti
                    if raw < a_max:
                        g_o += v_al * gauss
                        v_sig = -v_al * alpha
                        g_mx += v_sig * (ca * dx + cb * dy)
                        g_my += v_sig * (cb * dx + cc * dy)
                        g_a += v_sig * half * dx * dx
                        g_b += v_sig * dx * dy
                        g_c += v_sig * half * dy * dy
            e_mean[e, 0] = g_mx
            e_mean[e, 1] = g_my
            e_conic[e, 0] = g_a
            e_conic[e, 1] = g_b
            e_conic[e, 2] = g_c
            e_color[e, 0] = g_r
            e_color[e, 1] = g_g
            e_color[e, 2] = g_bl
            e_opac[e] = g_o
    n = means2d.shape[0]
    v_means2d = np.zeros((n, 2), dt)
    v_conics = np.zeros((n, 3), dt)
    v_colors = np.zeros((n, 3), dt)
    v_opac = np.zeros(n, dt)
    for e in range(m):
        g = ids[e]
        v_means2d[g, 0] += e_mean[e, 0]
        v_means2d[g, 1] += e_mean[e, 1]
        for k in range(3):
            v_conics[g, k] += e_conic[e, k]
            v_colors[g, k] += e_color[e, k]
        v_opac[g] += e_opac[e]
    return v_means2d, v_conics, v_colors, v_opac
