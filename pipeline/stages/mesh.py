"""mesh: TSDF fusion of the filtered depth maps into one surface (Open3D).

This first version fuses, cleans and decimates the mesh, colours its vertices from the
photos, and exports a vertex-coloured GLB; its renderer ray-casts the mesh and shows the
interpolated vertex colours (a view-independent "baked" look). The UV atlas (xatlas), the
baked texture and the view-dependent (unstructured-lumigraph) renderer of the mesh issue
are still to come.

Steps: TSDF fusion (Open3D VoxelBlockGrid) (voxel = scene radius x voxel_fraction unless voxel_size is set,
truncation `trunc_voxels` voxels) over the training views' depth maps with their colours;
marching cubes; removal of connected pieces under `min_piece_share` of the largest and of
triangles no training camera sees (outside every view frustum); quadric decimation to
`max_faces`. Output: `mesh.ply` (vertex colours), `mesh.glb` (exported to out/), `mesh.json`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ..imaging import read_rgb
from ..camera import Camera
from ..dag import Stage, StageContext
from ..errors import InputError
from ..o3d import import_open3d
from .depth import load_depths

MIN_FACES = 100
MIN_VIEW_PIXELS = 500  # a depth map with fewer depths is not fused
MIN_COVERAGE = 0.02  # share of all depth pixels below which fusion cannot make a surface


@dataclass(frozen=True)
class MeshParams:
    """voxel_size: TSDF voxel in scene units (0: scene radius x voxel_fraction).
    trunc_voxels: truncation distance in voxels. min_weight: fused weight a surface needs
    (about the number of views that saw it). min_piece_share: pieces with fewer
    triangles than this share of the largest are removed. max_faces: decimation target.
    blend: how the renderer colours the mesh, "ulr" (view-dependent texture mapping from the
    photos) or "baked" (vertex colours)."""

    voxel_size: float = 0.0
    voxel_fraction: float = 0.004
    trunc_voxels: float = 4.0
    min_weight: float = 1.0
    min_piece_share: float = 0.02
    max_faces: int = 300_000
    blend: str = "ulr"

    def __post_init__(self):
        if self.blend not in ("ulr", "baked"):
            raise ValueError("mesh.blend must be 'ulr' (view-dependent) or 'baked' (vertex colours)")
        if self.voxel_size < 0 or self.voxel_fraction <= 0 or self.trunc_voxels <= 0:
            raise ValueError("mesh.voxel_size, voxel_fraction and trunc_voxels must be positive")
        if self.max_faces < MIN_FACES:
            raise ValueError(f"mesh.max_faces must be >= {MIN_FACES}")


def o3d_intrinsic(cam: Camera) -> np.ndarray:
    """(3, 3) K in Open3D's convention: pixel centres at integers (COLMAP's are at +0.5)."""
    K = cam.K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def fuse(cams, depths, images, voxel: float, trunc_voxels: float, min_weight: float, progress=None):
    """TSDF-fuse (H, W) depth maps with (H, W, 3) uint8 RGB images -> legacy TriangleMesh.

    Open3D's tensor VoxelBlockGrid (the legacy ScalableTSDFVolume of Open3D 0.20 integrates
    nothing here). Surfaces need a fused weight >= min_weight (about that many views).
    """
    o3d = import_open3d()
    o3c = o3d.core
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"),
        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)),
        voxel_size=voxel,
        block_resolution=8,
        block_count=20000,
    )
    for name, d in depths.items():
        cam = cams[name]
        if np.count_nonzero(d > 0) < MIN_VIEW_PIXELS:  # Open3D aborts on (nearly) empty maps
            if progress:
                progress()
            continue
        depth_max = float(d.max()) * 1.01 if d.size and d.max() > 0 else 1.0
        K = o3c.Tensor(o3d_intrinsic(cam), o3c.float64)
        E = o3c.Tensor(cam.world_to_camera, o3c.float64)
        dimg = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(d[..., None], dtype=np.float32)))
        cimg = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(images[name], dtype=np.float32) / 255.0))
        coords = vbg.compute_unique_block_coordinates(dimg, K, E, 1.0, depth_max, trunc_voxels)
        vbg.integrate(coords, dimg, cimg, K, K, E, 1.0, depth_max, trunc_voxels)
        if progress:
            progress()
    return vbg.extract_triangle_mesh(weight_threshold=min_weight).to_legacy()


def clean(mesh, cams: list[Camera], min_piece_share: float):
    """Drop small disconnected pieces and triangles outside every camera's frustum."""
    if len(mesh.triangles) == 0:
        return mesh
    clusters, counts, _ = mesh.cluster_connected_triangles()
    clusters, counts = np.asarray(clusters), np.asarray(counts)
    small = counts[clusters] < min_piece_share * counts.max()
    mesh.remove_triangles_by_mask(small)
    tri = np.asarray(mesh.triangles)
    if len(tri):
        centroids = np.asarray(mesh.vertices)[tri].mean(axis=1)
        seen = np.zeros(len(tri), bool)
        for c in cams:
            uv, z = c.project(centroids)
            seen |= (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
        mesh.remove_triangles_by_mask(~seen)
    mesh.remove_unreferenced_vertices()
    return mesh


def run(ctx: StageContext) -> dict:
    o3d = import_open3d()
    p: MeshParams = ctx.params
    dep = ctx.inputs["depth"]
    cams, depths = load_depths(dep)
    if not depths:
        raise InputError("no depth maps to fuse (the depth stage produced none); the mesh needs depth")
    coverage = sum(int(np.count_nonzero(d > 0)) for d in depths.values()) / max(1, sum(d.size for d in depths.values()))
    if coverage < MIN_COVERAGE:
        raise InputError(
            f"the depth maps keep only {coverage:.2%} of their pixels, too little to fuse a surface "
            f"(needs {MIN_COVERAGE:.0%}); check the depth stage (depth.json, preview/)"
        )
    radius = json.loads(ctx.inputs["sfm"].file("scene.json").read_text())["radius"]
    voxel = p.voxel_size or radius * p.voxel_fraction
    images = {n: read_rgb(dep.file("images/" + n)) for n in depths}
    task = ctx.progress.task("TSDF fusion", len(depths))
    mesh = fuse(cams, depths, images, voxel, p.trunc_voxels, p.min_weight, progress=task.advance)
    task.done()
    raw_faces = len(mesh.triangles)
    mesh = clean(mesh, list(cams.values()), p.min_piece_share)
    if len(mesh.triangles) < MIN_FACES:
        raise InputError(
            f"fusion gave a mesh of {len(mesh.triangles)} triangles ({raw_faces} before cleaning) from depth maps "
            f"keeping {coverage:.1%} of their pixels: too little to fuse a surface; check the depth stage (depth.json, preview/)"
        )
    if len(mesh.triangles) > p.max_faces:
        mesh = mesh.simplify_quadric_decimation(target_number_of_triangles=p.max_faces)
        mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    o3d.io.write_triangle_mesh(str(ctx.out / "mesh.ply"), mesh)
    export_glb(mesh, ctx.out / "mesh.glb")
    info = {"voxel_size": voxel, "faces_fused": raw_faces, "faces": len(mesh.triangles), "vertices": len(mesh.vertices)}
    (ctx.out / "mesh.json").write_text(json.dumps(info, indent=1))
    ctx.info(f"{info['faces']} faces (fused {raw_faces}, voxel {voxel:.4f})")
    return info


def export_glb(mesh, path) -> None:
    """Vertex-coloured GLB with trimesh (opens in Blender and glTF viewers)."""
    import trimesh

    colors = (np.clip(np.asarray(mesh.vertex_colors), 0, 1) * 255).astype(np.uint8)
    tm = trimesh.Trimesh(
        vertices=np.asarray(mesh.vertices),
        faces=np.asarray(mesh.triangles),
        vertex_colors=np.column_stack([colors, np.full(len(colors), 255, np.uint8)]),
        process=False,
    )
    tm.export(str(path), file_type="glb")


STAGE = Stage(
    name="mesh",
    version="1",
    params=MeshParams,
    needs=("depth", "sfm", "split"),
    run=run,
    summary="TSDF fusion of the depth maps, cleaning, decimation, vertex colours, GLB",
    exports=(("mesh.glb", "mesh.glb"),),
)
