"""The ldi stage's sample-gathering kernels (numba; kept out of the stage module so that
importing the stage registry does not import numba): one view's depth samples carried into
a reference camera, their order by reference pixel and depth for merge_layers, and the
views that see through the merged layers."""

from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(inline="always")
def _to_world(x0, x1, x2, r, t):
    """A camera-frame point (x0, x1, x2) of the camera with world-to-camera pose r (3, 3),
    t (3,) in world coordinates: R^T (x - t)."""
    y0, y1, y2 = x0 - t[0], x1 - t[1], x2 - t[2]
    return (
        y0 * r[0, 0] + y1 * r[1, 0] + y2 * r[2, 0],
        y0 * r[0, 1] + y1 * r[1, 1] + y2 * r[2, 1],
        y0 * r[0, 2] + y1 * r[1, 2] + y2 * r[2, 2],
    )


@njit(inline="always")
def _to_camera(px, py, pz, r, t):
    """A world point in the frame of the camera with world-to-camera pose r, t: R p + t."""
    return (
        r[0, 0] * px + r[0, 1] * py + r[0, 2] * pz + t[0],
        r[1, 0] * px + r[1, 1] * py + r[1, 2] * pz + t[1],
        r[2, 0] * px + r[2, 1] * py + r[2, 2] * pz + t[2],
    )


@njit(inline="always")
def _to_pixel(cx, cy, cz, k):
    """A camera-frame point (cz > 0) to pixel coordinates (u, v) by intrinsics k (3, 3),
    as Camera.project."""
    return cx / cz * k[0, 0] + k[0, 2] + k[0, 1] * cy / cz, cy / cz * k[1, 1] + k[1, 2]


@njit(cache=True, parallel=True)
def samples_in_reference(depth, rgb, k_inv, r_src, t_src, r_ref, t_ref, k_ref, width, height):
    """Every pixel of a view with a depth, unprojected (Camera.unproject) and projected into
    the reference (Camera.project, Camera.in_frame), fused.

    depth (H, W) z-depth (0 = none), rgb (H, W, 3) uint8 (the photo as decoded: a quarter
    of the float photo's memory, for every view the stage holds); k_inv (3, 3) the view's
    inverse intrinsics, r_src (3, 3), t_src (3,) its world-to-camera pose; r_ref, t_ref,
    k_ref the reference's, width, height its size in pixels. Returns, for the view's pixels
    with a depth in row-major order: pix (N,) int64 the reference pixel (row * width +
    column; -1 outside its frame or behind it), z (N,) the depth there, color (N, 3) float32
    in [0, 1] (value / 255 in float32, as io.images.rgb_float), and
    weight (N,) the cosine between the view's and the reference's rays to the point,
    clipped to [0.05, 1]."""
    h, w = depth.shape
    start = np.zeros(h + 1, np.int64)  # the first sample of each row
    for i in range(h):
        c = 0
        for j in range(w):
            if depth[i, j] > 0:
                c += 1
        start[i + 1] = start[i] + c
    n = start[h]
    pix = np.full(n, -1, np.int64)
    z = np.zeros(n)
    color = np.zeros((n, 3), np.float32)
    weight = np.zeros(n)
    c_src = -(r_src.T @ t_src)
    c_ref = -(r_ref.T @ t_ref)
    for i in prange(h):
        k = start[i]
        for j in range(w):
            d = depth[i, j]
            if not d > 0:
                continue
            u, v = j + 0.5, i + 0.5
            # the camera-frame point K^-1 [u, v, 1] d, to the world, into the reference
            px, py, pz = _to_world(
                (k_inv[0, 0] * u + k_inv[0, 1] * v + k_inv[0, 2]) * d,
                (k_inv[1, 0] * u + k_inv[1, 1] * v + k_inv[1, 2]) * d,
                (k_inv[2, 0] * u + k_inv[2, 1] * v + k_inv[2, 2]) * d,
                r_src, t_src,
            )
            cx, cy, cz = _to_camera(px, py, pz, r_ref, t_ref)
            if cz > 0:
                uu, vv = _to_pixel(cx, cy, cz, k_ref)
                if uu >= 0 and uu < width and vv >= 0 and vv < height:
                    pix[k] = np.int64(np.floor(vv)) * width + np.int64(np.floor(uu))
                    z[k] = cz
                    color[k, 0] = np.float32(rgb[i, j, 0]) / np.float32(255.0)
                    color[k, 1] = np.float32(rgb[i, j, 1]) / np.float32(255.0)
                    color[k, 2] = np.float32(rgb[i, j, 2]) / np.float32(255.0)
                    a0, a1, a2 = px - c_src[0], py - c_src[1], pz - c_src[2]
                    b0, b1, b2 = px - c_ref[0], py - c_ref[1], pz - c_ref[2]
                    cos = (a0 * b0 + a1 * b1 + a2 * b2) / (
                        np.sqrt(a0 * a0 + a1 * a1 + a2 * a2) * np.sqrt(b0 * b0 + b1 * b1 + b2 * b2) + 1e-12
                    )
                    weight[k] = min(max(cos, 0.05), 1.0)
            k += 1
    return pix, z, color, weight


@njit(cache=True, parallel=True)
def order_by_pixel_and_depth(pix, z, n_pixels):
    """The permutation that sorts samples by pixel, then depth, ties in their given order
    (np.lexsort((z, pix))): pix (N,) int64 in [0, n_pixels), z (N,). A counting sort by
    pixel, then each pixel's few samples sorted by z in place (insertion sort, stable)."""
    n = pix.shape[0]
    start = np.zeros(n_pixels + 1, np.int64)
    for k in range(n):
        start[pix[k] + 1] += 1
    for p in range(n_pixels):
        start[p + 1] += start[p]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for k in range(n):
        order[fill[pix[k]]] = k
        fill[pix[k]] += 1
    for p in prange(n_pixels):
        for a in range(start[p] + 1, start[p + 1]):
            cur = order[a]
            zc = z[cur]
            b = a - 1
            while b >= start[p] and z[order[b]] > zc:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = cur
    return order


@njit(cache=True, parallel=True)
def count_seen_through(offsets, layer_z, ref_width, k_ref_inv, r_ref, t_ref, depth, k_src, r_src, t_src, tol, out):
    """Add 1 to out[m] for each layer m of a reference LDI that a view sees through: the
    layer's point (its pixel's centre at its depth) projects into the view's frame, in front
    of it, and the view's depth there lies beyond the point's by more than tol (relative):
    the view sees a surface behind the point, so the point floats in space the view sees empty.

    offsets (H*W + 1,), layer_z (M,) z-depths as from merge_layers; ref_width the
    reference's width in pixels, k_ref_inv (3, 3) its inverse intrinsics, r_ref (3, 3),
    t_ref (3,) its world-to-camera pose; depth (h, w) the view's z-depths (0 = none), k_src,
    r_src, t_src its intrinsics and pose; out (M,) float, added to."""
    n_pixels = offsets.shape[0] - 1
    h, w = depth.shape
    for p in prange(n_pixels):
        a, b = offsets[p], offsets[p + 1]
        if a == b:
            continue
        u = p % ref_width + 0.5
        v = p // ref_width + 0.5
        # the reference's ray through the pixel in its camera frame, per unit of z: K^-1 [u, v, 1]
        r0 = k_ref_inv[0, 0] * u + k_ref_inv[0, 1] * v + k_ref_inv[0, 2]
        r1 = k_ref_inv[1, 0] * u + k_ref_inv[1, 1] * v + k_ref_inv[1, 2]
        r2 = k_ref_inv[2, 0] * u + k_ref_inv[2, 1] * v + k_ref_inv[2, 2]
        for m in range(a, b):
            d = layer_z[m]
            px, py, pz = _to_world(r0 * d, r1 * d, r2 * d, r_ref, t_ref)
            cx, cy, cz = _to_camera(px, py, pz, r_src, t_src)
            if not cz > 0:
                continue
            uu, vv = _to_pixel(cx, cy, cz, k_src)
            if uu >= 0 and uu < w and vv >= 0 and vv < h:
                if depth[np.int64(vv), np.int64(uu)] > cz * (1.0 + tol):
                    out[m] += 1.0
