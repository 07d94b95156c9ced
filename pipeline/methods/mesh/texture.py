"""UV atlas (xatlas) and a baked, view-independent texture for a mesh.

`make_atlas` charts and packs the mesh (xatlas) into a square texture of `size` texels with
a padding between charts. `bake_texture` rasterizes every triangle in UV space; each
texel's surface point takes the colours of the photos that see it (visible: the photo's
own ray-cast depth of the mesh agrees within VISIBILITY_TOL; inside its frame), weighted by
cos^2 of the angle between the surface normal and the direction to the camera, so grazing
views count little. Texels no photo sees take the interpolated vertex colour. The charts
are then dilated into the padding (seam-aware: bilinear filtering at a chart border reads
the chart's own colours, not the background).

Texture convention (glTF, trimesh): uv (0, 0) is the bottom-left of the image, texel row r
of an S x S image covers v in [1 - (r + 1) / S, 1 - r / S].
"""

from __future__ import annotations

import numpy as np
from numba import njit

VISIBILITY_TOL = 0.01
DILATE_PASSES = 4


def make_atlas(vertices: np.ndarray, faces: np.ndarray, size: int, padding: int = 2):
    """-> (vertex_map (V',) int into `vertices`, faces (F, 3) into the new vertices,
    uvs (V', 2) in [0, 1])."""
    import xatlas

    atlas = xatlas.Atlas()
    atlas.add_mesh(vertices.astype(np.float32), faces.astype(np.uint32))
    pack = xatlas.PackOptions()
    pack.resolution = size
    pack.padding = padding
    pack.bilinear = True
    atlas.generate(xatlas.ChartOptions(), pack)
    vmap, new_faces, uvs = atlas[0]
    return vmap.astype(np.int64), new_faces.astype(np.int64), uvs.astype(np.float64)


@njit(cache=True)
def rasterize_uv(tri_uv, size):
    """tri_uv (F, 3, 2) texel coordinates (x right, y down) -> face id (S, S) int32 (-1 =
    none) and barycentric weights (S, S, 3) of the texel centres."""
    face = np.full((size, size), -1, np.int32)
    bary = np.zeros((size, size, 3), np.float64)
    for f in range(tri_uv.shape[0]):
        x0, y0 = tri_uv[f, 0, 0], tri_uv[f, 0, 1]
        x1, y1 = tri_uv[f, 1, 0], tri_uv[f, 1, 1]
        x2, y2 = tri_uv[f, 2, 0], tri_uv[f, 2, 1]
        det = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        if abs(det) < 1e-12:
            continue
        xa = max(0, int(np.floor(min(x0, min(x1, x2)))))
        xb = min(size - 1, int(np.ceil(max(x0, max(x1, x2)))))
        ya = max(0, int(np.floor(min(y0, min(y1, y2)))))
        yb = min(size - 1, int(np.ceil(max(y0, max(y1, y2)))))
        for y in range(ya, yb + 1):
            for x in range(xa, xb + 1):
                px, py = x + 0.5, y + 0.5
                a = ((y1 - y2) * (px - x2) + (x2 - x1) * (py - y2)) / det
                b = ((y2 - y0) * (px - x2) + (x0 - x2) * (py - y2)) / det
                c = 1.0 - a - b
                if a >= -1e-9 and b >= -1e-9 and c >= -1e-9:
                    face[y, x] = f
                    bary[y, x, 0] = a
                    bary[y, x, 1] = b
                    bary[y, x, 2] = c
    return face, bary


@njit(cache=True)
def dilate(tex, filled, passes):
    """Grow the filled texels of tex (S, S, 3) into empty neighbours (mean of the filled
    4-neighbours), `passes` times."""
    s = tex.shape[0]
    for _ in range(passes):
        new = filled.copy()
        out = tex.copy()
        for y in range(s):
            for x in range(s):
                if filled[y, x]:
                    continue
                acc0 = 0.0
                acc1 = 0.0
                acc2 = 0.0
                n = 0
                for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    yy, xx = y + dy, x + dx
                    if 0 <= yy < s and 0 <= xx < s and filled[yy, xx]:
                        acc0 += tex[yy, xx, 0]
                        acc1 += tex[yy, xx, 1]
                        acc2 += tex[yy, xx, 2]
                        n += 1
                if n:
                    out[y, x, 0] = acc0 / n
                    out[y, x, 1] = acc1 / n
                    out[y, x, 2] = acc2 / n
                    new[y, x] = True
        tex[:] = out
        filled[:] = new
    return tex, filled


def bake_texture(vertices, faces, uvs, vertex_colors, views, size: int, cast_depth):
    """Baked texture (S, S, 3) float32 in [0, 1] and the share of chart texels a photo saw.

    vertices (V, 3), faces (F, 3), uvs (V, 2) in [0, 1], vertex_colors (V, 3) in [0, 1],
    views: [(Camera, rgb (H, W, 3) float32)], cast_depth(camera) -> (H, W) z-depth of the
    mesh seen from that camera (inf where it misses).
    """
    from ...io.images import sample_bilinear

    tri_uv = np.stack([uvs[faces][..., 0] * size, (1.0 - uvs[faces][..., 1]) * size], axis=-1)
    face, bary = rasterize_uv(tri_uv, size)
    ys, xs = np.nonzero(face >= 0)
    f = face[ys, xs]
    w = bary[ys, xs]
    pts = np.einsum("nk,nkd->nd", w, vertices[faces[f]])
    base = np.einsum("nk,nkd->nd", w, vertex_colors[faces[f]])
    e1 = vertices[faces[:, 1]] - vertices[faces[:, 0]]
    e2 = vertices[faces[:, 2]] - vertices[faces[:, 0]]
    normals = np.cross(e1, e2)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    nrm = normals[f]
    acc = np.zeros((len(pts), 3))
    wsum = np.zeros(len(pts))
    for cam, rgb in views:
        uv, z = cam.project(pts)
        inside = cam.in_frame(uv, z)
        if not inside.any():
            continue
        depth = cast_depth(cam)
        idx = np.nonzero(inside)[0]
        px = np.minimum(uv[idx].astype(np.int64), [cam.width - 1, cam.height - 1])
        seen = np.abs(depth[px[:, 1], px[:, 0]] - z[idx]) <= VISIBILITY_TOL * z[idx]
        idx = idx[seen]
        if not len(idx):
            continue
        to_cam = cam.center - pts[idx]
        cos = np.abs(np.sum(nrm[idx] * to_cam, axis=1)) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-12)
        wt = cos**2
        acc[idx] += wt[:, None] * sample_bilinear(rgb, uv[idx, 0] - 0.5, uv[idx, 1] - 0.5)
        wsum[idx] += wt
    seen_any = wsum > 1e-6
    colors = np.where(seen_any[:, None], acc / np.maximum(wsum, 1e-12)[:, None], base)
    tex = np.zeros((size, size, 3), np.float64)
    tex[ys, xs] = colors
    filled = face >= 0
    tex, _ = dilate(tex, filled.copy(), DILATE_PASSES)
    return np.clip(tex, 0, 1).astype(np.float32), float(seen_any.mean()) if len(seen_any) else 0.0
