"""Ray casting a triangle mesh through every pixel of a camera (Open3D RaycastingScene)."""

from __future__ import annotations

import numpy as np

from ..io.o3d import import_open3d
from .camera import Camera


def raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
    """An Open3D RaycastingScene of one mesh: vertices (V, 3), faces (F, 3) int."""
    o3d = import_open3d()
    tmesh = o3d.t.geometry.TriangleMesh()
    tmesh.vertex.positions = o3d.core.Tensor(np.asarray(vertices, np.float32))
    tmesh.triangle.indices = o3d.core.Tensor(np.asarray(faces, np.int32))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tmesh)
    return scene


def cast_rays(scene, camera: Camera):
    """Ray-cast an Open3D RaycastingScene through every pixel centre of `camera`.
    Returns (H*W,) z-depth (inf = miss), primitive ids, (H*W, 2) primitive uvs and the
    (H*W, 3) ray directions (scaled so that camera z = 1, hence t_hit is the z-depth)."""
    o3d = import_open3d()
    dirs = camera.pixel_rays().reshape(-1, 3)
    rays = np.concatenate([np.broadcast_to(camera.center, dirs.shape), dirs], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    return hit["t_hit"].numpy(), hit["primitive_ids"].numpy().astype(np.int64), hit["primitive_uvs"].numpy(), dirs
