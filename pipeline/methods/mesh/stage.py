"""mesh: TSDF fusion of the filtered depth maps into one surface (Open3D).

The stage fuses, cleans and decimates the mesh and colours its vertices from the photos;
a copy decimated to `atlas_faces` gets a UV atlas (xatlas) and a baked view-independent
texture from the training photos (pipeline.methods.mesh.texture), exported as a textured GLB. The
renderer (render.py) paints the full mesh view-dependently from the photos
(`blend = "ulr"`) or shows the baked texture (`blend = "baked"`).

Steps: TSDF fusion (Open3D VoxelBlockGrid) (voxel = scene radius x voxel_fraction unless voxel_size is set,
truncation `trunc_voxels` voxels) over the training views' depth maps with their colours;
marching cubes; with `fill_holes = "poisson"` (default), a screened Poisson surface
(Kazhdan & Hoppe 2013) over the fused vertices and their normals replaces it, closing the
holes that multi-view stereo leaves in textureless and dark regions, trimmed to within
`fill_max_gap` x scene radius of the fused surface and carved where the depth maps of at
least two training views see through it; removal of connected pieces under
`min_piece_share` of the largest and of triangles no training camera sees (outside every
view frustum); quadric decimation to `max_faces`. Output: `mesh.ply` (vertex colours), `textured.npz` (vertices, faces, uvs of the
atlas copy), `texture.png`, `mesh.glb` (textured; exported to out/), `mesh.json`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ...core.cache import Artifact
from ...core.errors import InputError
from ...core.params import Params, param
from ...core.stage import Stage, StageContext
from ...geometry.camera import Camera
from ...io.images import read_rgb
from ...io.o3d import import_open3d
from ...render import BACKGROUND_HELP, BackgroundChoice
from ...stages.depth import read_depth
from ...stages.sfm import read_sfm
from ...stages.split import read_split

MIN_FACES = 100
MIN_VIEW_PIXELS = 500  # a depth map with fewer depths is not fused
MIN_COVERAGE = 0.02  # share of all depth pixels below which fusion cannot make a surface
CARVE_TOLERANCE = 0.03  # relative depth margin before a view's depth map "sees through" a surface
CARVE_VIEWS = 2  # views that must see through a Poisson vertex to remove it,
CARVE_SHARE = 0.5  # and this share of the views that have it in their frame
CARVE_WINDOW = 5  # px: a view sees through a vertex only if all depths in this window lie behind it


@dataclass(frozen=True)
class MeshParams(Params):
    voxel_size: float = param(0.0, "TSDF voxel in scene units; 0: scene radius x voxel_fraction", ge=0)
    voxel_fraction: float = param(0.004, "TSDF voxel as a share of the scene radius, when voxel_size is 0", gt=0)
    trunc_voxels: float = param(4.0, "TSDF truncation distance in voxels", gt=0)
    min_weight: float = param(1.0, "fused weight a surface needs (about the number of views that saw it)", ge=0)
    min_piece_share: float = param(0.0005, "connected pieces with fewer triangles than this share of the largest are removed", ge=0, le=1)
    max_faces: int = param(300_000, "decimation target, triangles", ge=MIN_FACES)
    blend: Literal["ulr", "baked"] = param("ulr", "how the renderer colours the mesh: ulr (view-dependent, from the photos) or baked (the baked texture)")
    atlas_faces: int = param(50_000, "the textured copy (UV atlas, baked texture, GLB) has at most this many triangles", ge=MIN_FACES)
    texture_size: int = param(2048, "side of the square baked texture in texels", ge=64, le=8192)
    fill_holes: Literal["poisson", "off"] = param("poisson", "poisson: the fused surface re-fitted by screened Poisson reconstruction, holes closed; off: the TSDF surface")
    poisson_depth: int = param(9, "octree depth of the Poisson solve (9: cells of about 1/512 of the scene)", ge=5, le=12)
    fill_max_gap: float = param(0.3, "Poisson surface farther than this share of the scene radius from the fused surface is dropped", gt=0)
    backdrop: bool = param(True, "with blend ulr, pixels that miss the mesh are blended from the photos on a sphere beyond it")
    background: BackgroundChoice = param("auto", BACKGROUND_HELP)
    photo_max_size: int = param(1600, "the photos the renderer blends and the texture is baked from are downscaled to at most this many pixels on their longest side", ge=64)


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


def fill_holes(mesh, cams: dict, depths: dict, octree_depth: int, max_gap: float):
    """Screened Poisson surface over the vertices (with normals and colours) of the fused
    mesh, trimmed: vertices farther than `max_gap` (scene units) from every fused vertex,
    and vertices that at least CARVE_VIEWS depth maps, and CARVE_SHARE of the views that
    have the vertex in their frame, see through (every observed depth in a CARVE_WINDOW
    window around the vertex's pixel lies behind it by more than CARVE_TOLERANCE, so the
    Poisson surface crosses space known to be empty; the window keeps silhouettes, where a
    pixel just off an object sees the background, from voting; the share keeps the few
    outliers that dark, textureless regions leave in some depth maps from carving the
    fill there), are removed with their triangles. Returns a legacy TriangleMesh."""
    from scipy.ndimage import minimum_filter
    from scipy.spatial import cKDTree

    o3d = import_open3d()
    mesh.compute_vertex_normals()
    used = np.unique(np.asarray(mesh.triangles))  # vertices of the surface, not strays
    vec = o3d.utility.Vector3dVector
    points = np.asarray(mesh.vertices)[used]
    pcd = o3d.geometry.PointCloud(vec(points))
    pcd.normals = vec(np.asarray(mesh.vertex_normals)[used])
    if mesh.has_vertex_colors():
        pcd.colors = vec(np.asarray(mesh.vertex_colors)[used])
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        # one thread: Open3D's threaded Poisson solve crashes now and then (SIGSEGV inside
        # CreateFromPointCloudPoisson, isl-org/Open3D#6828); one thread is about 1.4x slower
        poisson, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=octree_depth, n_threads=1)
    V = np.asarray(poisson.vertices)
    gap = cKDTree(points).query(V, distance_upper_bound=max_gap)[0]
    remove = ~np.isfinite(gap)
    through = np.zeros(len(V), np.int32)  # views whose depth lies behind the vertex
    looks = np.zeros(len(V), np.int32)  # views whose frame the vertex is in
    for name, d in depths.items():  # cams are at the depth maps' resolution
        uv, z = cams[name].project(V)
        near = minimum_filter(np.where(d > 0, d, np.inf), size=CARVE_WINDOW)
        near[~np.isfinite(near)] = 0.0
        inside = cams[name].in_frame(uv, z)
        px = uv[inside].astype(np.int64)
        seen_near = np.zeros(len(V))
        seen_near[inside] = near[px[:, 1], px[:, 0]]
        through += (seen_near > 0) & (z * (1 + CARVE_TOLERANCE) < seen_near)
        looks += inside
    remove |= (through >= CARVE_VIEWS) & (through >= CARVE_SHARE * looks)
    poisson.remove_vertices_by_mask(remove)
    return poisson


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
            seen |= c.in_frame(uv, z)
        mesh.remove_triangles_by_mask(~seen)
    mesh.remove_unreferenced_vertices()
    return mesh


def run(ctx: StageContext) -> dict:
    o3d = import_open3d()
    p: MeshParams = ctx.params
    dmaps = read_depth(ctx.inputs["depth"])
    cams, depths = dmaps.cameras, dmaps.depths
    if not depths:
        raise InputError("no depth maps to fuse (the depth stage produced none); the mesh needs depth")
    coverage = sum(int(np.count_nonzero(d > 0)) for d in depths.values()) / max(1, sum(d.size for d in depths.values()))
    if coverage < MIN_COVERAGE:
        raise InputError(
            f"the depth maps keep only {coverage:.2%} of their pixels, too little to fuse a surface "
            f"(needs {MIN_COVERAGE:.0%}); check the depth stage (depth.json, preview/)"
        )
    radius = read_sfm(ctx.inputs["sfm"]).radius
    voxel = p.voxel_size or radius * p.voxel_fraction
    images = {n: read_rgb(dmaps.image_path(n)) for n in depths}
    task = ctx.progress.task("TSDF fusion", len(depths))
    mesh = fuse(cams, depths, images, voxel, p.trunc_voxels, p.min_weight, progress=task.advance)
    task.done()
    raw_faces = len(mesh.triangles)
    if p.fill_holes == "poisson" and raw_faces >= MIN_FACES:
        task = ctx.progress.task("Poisson hole filling", None)
        mesh = fill_holes(mesh, cams, depths, p.poisson_depth, p.fill_max_gap * radius)
        task.done()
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
    tex_info = texture_mesh(ctx, mesh, p)
    info = {"voxel_size": voxel, "faces_fused": raw_faces, "faces": len(mesh.triangles), "vertices": len(mesh.vertices), **tex_info}
    (ctx.out / "mesh.json").write_text(json.dumps(info, indent=1))
    ctx.info(f"{info['faces']} faces (fused {raw_faces}, voxel {voxel:.4f})")
    return info


def texture_mesh(ctx: StageContext, mesh, p: MeshParams) -> dict:
    """UV atlas and baked texture of a copy decimated to p.atlas_faces; writes
    textured.npz, texture.png and the textured mesh.glb."""
    import cv2

    from ...geometry.raycast import cast_rays, raycasting_scene
    from .texture import bake_texture, make_atlas

    copy = mesh
    if len(mesh.triangles) > p.atlas_faces:
        copy = mesh.simplify_quadric_decimation(target_number_of_triangles=p.atlas_faces)
        copy.remove_unreferenced_vertices()
    V = np.asarray(copy.vertices)
    F = np.asarray(copy.triangles)
    C = np.clip(np.asarray(copy.vertex_colors), 0, 1) if copy.has_vertex_colors() else np.full((len(V), 3), 0.5)
    task = ctx.progress.task("UV atlas (xatlas)", None)
    vmap, faces, uvs = make_atlas(V, F, p.texture_size)
    task.done()
    verts, vcol = V[vmap], C[vmap]
    scene = raycasting_scene(verts, faces)

    def cast_depth(cam):
        return cast_rays(scene, cam)[0].reshape(cam.height, cam.width)

    views = read_sfm(ctx.inputs["sfm"]).views(read_split(ctx.inputs["split"]).train, max_size=p.photo_max_size)
    task = ctx.progress.task("baking the texture", None)
    tex, seen = bake_texture(verts, faces, uvs, vcol, views, p.texture_size, cast_depth)
    task.done()
    tex8 = np.clip(np.round(tex * 255), 0, 255).astype(np.uint8)
    cv2.imwrite(str(ctx.out / "texture.png"), cv2.cvtColor(tex8, cv2.COLOR_RGB2BGR))
    np.savez(ctx.out / "textured.npz", vertices=verts.astype(np.float32), faces=faces.astype(np.int32), uvs=uvs.astype(np.float32))
    export_glb(verts, faces, uvs, tex8, ctx.out / "mesh.glb")
    return {"textured_faces": int(len(faces)), "texture_size": p.texture_size, "texels_seen": seen}


def export_glb(vertices, faces, uvs, texture, path) -> None:
    """Textured GLB with trimesh (opens in Blender and glTF viewers). texture (S, S, 3) uint8."""
    import trimesh
    from PIL import Image

    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(texture), metallicFactor=0.0, roughnessFactor=1.0)
    tm = trimesh.Trimesh(
        vertices=vertices, faces=faces, visual=trimesh.visual.TextureVisuals(uv=uvs, material=material), process=False
    )
    tm.export(str(path), file_type="glb")


def space_needed(inputs, params: MeshParams, source) -> int:
    """The mesh (about 100 bytes a face), its textured copy and GLB, and the texture."""
    return int(params.max_faces * 100 + params.atlas_faces * 200 + params.texture_size**2 * 6)


STAGE = Stage(
    name="mesh",
    version="3",
    params=MeshParams,
    needs=("depth", "sfm", "split"),
    run=run,
    summary="TSDF fusion of the depth maps, Poisson hole filling, cleaning, decimation, UV atlas, baked texture, textured GLB",
    exports=(("mesh.glb", "mesh.glb"),),
    isolated=True,
    space=space_needed,
)


@dataclass(frozen=True)
class MeshArtifact:
    """The typed contents of a mesh artifact. vertices (V, 3) float64, faces (F, 3) int64,
    colors (V, 3) float in [0, 1] of the full mesh; the UV-atlas copy: atlas_vertices
    (A, 3) float32, atlas_faces (G, 3) int32, uvs (A, 2) float32 (glTF: (0, 0) bottom
    left) and texture (S, S, 3) float32, or None where the artifact has none."""

    params: MeshParams
    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray
    atlas_vertices: np.ndarray | None
    atlas_faces: np.ndarray | None
    uvs: np.ndarray | None
    texture: np.ndarray | None


def read_mesh(artifact: Artifact, with_atlas: bool = True) -> MeshArtifact:
    from ...io.images import read_rgb_float

    o3d = import_open3d()
    m = o3d.io.read_triangle_mesh(str(artifact.file("mesh.ply")))
    atlas = [None] * 4
    if with_atlas and artifact.file("textured.npz").is_file():
        with np.load(artifact.file("textured.npz")) as z:
            atlas = [z["vertices"], z["faces"], z["uvs"], read_rgb_float(artifact.file("texture.png"))]
    return MeshArtifact(STAGE.params_of(artifact), np.asarray(m.vertices), np.asarray(m.triangles), np.asarray(m.vertex_colors), *atlas)
