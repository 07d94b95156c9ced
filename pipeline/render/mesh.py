"""Rendering the fused mesh by ray casting (Open3D RaycastingScene).

Per pixel of the camera: the first triangle hit, its barycentric-interpolated vertex
colour, and the hit's z-depth. Pixels that miss the mesh get the background. (The
view-dependent texture-mapping renderer is still to come; this is the baked look.)
"""

from __future__ import annotations

import numpy as np

from ..camera import Camera
from ..o3d import import_open3d
from . import BACKGROUND, RenderResult


class MeshProxy:
    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray):
        o3d = import_open3d()
        self._o3d = o3d
        self.faces = faces.astype(np.int64)
        self.colors = colors.astype(np.float32)
        tmesh = o3d.t.geometry.TriangleMesh()
        tmesh.vertex.positions = o3d.core.Tensor(vertices.astype(np.float32))
        tmesh.triangle.indices = o3d.core.Tensor(faces.astype(np.int32))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(tmesh)

    @classmethod
    def load(cls, mesh_artifact) -> "MeshProxy":
        o3d = import_open3d()
        m = o3d.io.read_triangle_mesh(str(mesh_artifact.file("mesh.ply")))
        return cls(np.asarray(m.vertices), np.asarray(m.triangles), np.asarray(m.vertex_colors))

    def render(self, camera: Camera) -> RenderResult:
        H, W = camera.height, camera.width
        dirs = camera.pixel_rays().reshape(-1, 3)  # camera z = 1: t_hit is the z-depth
        rays = np.concatenate([np.broadcast_to(camera.center, dirs.shape), dirs], axis=1).astype(np.float32)
        hit = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        uv = hit["primitive_uvs"].numpy()
        ok = np.isfinite(t)
        rgb = np.broadcast_to(BACKGROUND, (H * W, 3)).copy()
        if ok.any():
            tri = self.faces[prim[ok]]
            w1, w2 = uv[ok, 0:1], uv[ok, 1:2]
            c = (1 - w1 - w2) * self.colors[tri[:, 0]] + w1 * self.colors[tri[:, 1]] + w2 * self.colors[tri[:, 2]]
            rgb[ok] = c
        depth = np.where(ok, t, 0.0).astype(np.float32).reshape(H, W)
        return RenderResult(rgb.reshape(H, W, 3).astype(np.float32), ok.reshape(H, W).astype(np.float32), depth)
