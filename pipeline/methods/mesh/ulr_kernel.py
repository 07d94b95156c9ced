"""The unstructured-lumigraph blend of render.py as one numba kernel (parallel
over surface points, fused over the candidate photos: the numpy version built a dozen
(candidates, points) temporaries per frame and ran on one core)."""

from __future__ import annotations

import numpy as np
from numba import njit, prange

CHUNK = 2048  # points per parallel work item


@njit(inline="always")
def _bilinear(img, s, x, y, out, w):
    """out += w * img[s] sampled at (x, y), pixel centres at integers, edges replicated."""
    h, wd = img.shape[1], img.shape[2]
    x = min(max(x, 0.0), wd - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0, y0 = int(x), int(y)
    x1, y1 = min(x0 + 1, wd - 1), min(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    for c in range(3):
        top = img[s, y0, x0, c] * (1 - fx) + img[s, y0, x1, c] * fx
        bot = img[s, y1, x0, c] * (1 - fx) + img[s, y1, x1, c] * fx
        out[c] += w * (top * (1 - fy) + bot * fy)


@njit(parallel=True, fastmath=True, cache=True)
def ulr_blend(pts, novel_center, cands, Rs, ts, Ks, centers, sizes, images, depths, k, vis_tol, feather_frac,
              beyond_mesh=False):
    """Blend the candidate photos at surface points.

    pts (N, 3) float32 world points; novel_center (3,); cands (S,) int64 indices into the
    per-photo arrays Rs (P, 3, 3), ts (P, 3), Ks (P, 3, 3), centers (P, 3), sizes (P, 2)
    int64 (width, height), images (P, Hmax, Wmax, 3) float32 and depths (P, Hmax, Wmax) the
    photo's own ray-cast depth of the mesh (inf = miss). Returns (N, 3) colours and (N,) bool
    (some photo sees the point). Penalties, threshold and weights as MeshProxy documents.
    A photo sees a point where its ray-cast depth agrees with the point's within vis_tol; with
    beyond_mesh (points behind the mesh, the background) where the mesh does not hide it.
    """
    n = pts.shape[0]
    S = cands.shape[0]
    out = np.zeros((n, 3), np.float32)
    covered = np.zeros(n, np.bool_)
    n_chunks = (n + CHUNK - 1) // CHUNK
    for ch in prange(n_chunks):
        pen = np.empty(S, np.float32)
        fade = np.empty(S, np.float32)
        us = np.empty(S, np.float32)
        vs = np.empty(S, np.float32)
        srt = np.empty(S, np.float32)
        col = np.empty(3, np.float32)
        for p in range(ch * CHUNK, min(n, (ch + 1) * CHUNK)):
            x0, x1, x2 = pts[p, 0], pts[p, 1], pts[p, 2]
            a0, a1, a2 = novel_center[0] - x0, novel_center[1] - x1, novel_center[2] - x2
            d_novel = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            a0, a1, a2 = a0 / d_novel, a1 / d_novel, a2 / d_novel
            for j in range(S):
                s = cands[j]
                pen[j] = np.inf
                fade[j] = 0.0
                R, t, K = Rs[s], ts[s], Ks[s]
                pz = R[2, 0] * x0 + R[2, 1] * x1 + R[2, 2] * x2 + t[2]
                if pz <= 0:
                    continue
                px = R[0, 0] * x0 + R[0, 1] * x1 + R[0, 2] * x2 + t[0]
                py = R[1, 0] * x0 + R[1, 1] * x1 + R[1, 2] * x2 + t[1]
                u = K[0, 0] * px / pz + K[0, 2]
                v = K[1, 1] * py / pz + K[1, 2]
                w, h = sizes[s, 0], sizes[s, 1]
                if not (u >= 0 and u < w and v >= 0 and v < h):
                    continue
                surf = depths[s, int(v), int(u)]
                if beyond_mesh:
                    if surf < pz * (1 - vis_tol):  # the mesh is in front of it
                        continue
                elif not abs(surf - pz) < vis_tol * pz:  # an inf surface (a miss) fails
                    continue
                b0, b1, b2 = centers[s, 0] - x0, centers[s, 1] - x1, centers[s, 2] - x2
                d_src = max(np.sqrt(b0 * b0 + b1 * b1 + b2 * b2), 1e-12)
                cos = (b0 * a0 + b1 * a1 + b2 * a2) / d_src
                angle = np.arccos(min(1.0, max(-1.0, cos)))
                resolution = max(0.0, (d_src - d_novel) / d_src)
                pen[j] = angle + 0.1 * resolution + 1e-4
                edge = min(min(u, w - u), min(v, h - v))
                fade[j] = min(1.0, max(0.0, edge / (feather_frac * min(w, h))))
                us[j] = u
                vs[j] = v
            # threshold: the (k+1)-th smallest penalty; with fewer than k+1 visible photos,
            # 1.5x the largest finite one
            srt[:] = pen
            srt.sort()
            thresh = srt[k] if S > k else np.inf
            if not np.isfinite(thresh):
                finite_max = 0.0
                for j in range(S):
                    if np.isfinite(pen[j]):
                        finite_max = max(finite_max, pen[j])
                thresh = finite_max * 1.5 + 1e-6
            wsum = 0.0
            col[:] = 0.0
            for j in range(S):
                if pen[j] < thresh:
                    wj = (1 - pen[j] / thresh) / pen[j] * fade[j]
                    if wj > 0:
                        wsum += wj
                        _bilinear(images, cands[j], us[j] - 0.5, vs[j] - 0.5, col, wj)
            if wsum > 1e-9:
                covered[p] = True
                for c in range(3):
                    out[p, c] = col[c] / wsum
    return out, covered
