"""mesh (first version): TSDF fusion, decimation to the face budget, GLB export, the
failure path of depth maps that cover almost nothing."""

import numpy as np
import pytest

from conftest import SMALL_DEPTH as DEPTH
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline
from pipeline.core.errors import StageFailed
from pipeline.stages.sfm import read_sfm


@pytest.fixture(scope="module")
def depth_run(small_depth_run):
    return small_depth_run


def test_mesh_is_fused_decimated_and_exported(depth_run):
    import trimesh

    photos, wd = depth_run
    cfg = build_config(None, DEPTH + ("mesh.max_faces=3000",), {})
    records, arts = run_pipeline(photos, wd, cfg, until="mesh", show_progress=False)
    info = arts["mesh"].data
    assert info["faces_fused"] > 3000, "the fused mesh should exceed the budget"
    assert info["faces"] <= 3000 and info["faces"] > 1000, "over the budget: decimated, not refused"
    glb = trimesh.load(arts["mesh"].file("mesh.glb"), force="mesh")
    assert len(glb.faces) == info["faces"]
    # the surface lies where the true scene is: vertices close to the SfM points' extent

    xyz, _, _ = read_sfm(arts["sfm"]).points
    lo, hi = np.percentile(xyz, 1, axis=0), np.percentile(xyz, 99, axis=0)
    v = np.asarray(glb.vertices)
    inside = np.all((v > lo - 0.2 * (hi - lo)) & (v < hi + 0.2 * (hi - lo)), axis=1)
    assert inside.mean() > 0.9


def test_depth_that_covers_almost_nothing_is_a_clear_error(depth_run, monkeypatch):
    from pipeline.methods.mesh import stage as mesh_stage

    photos, wd = depth_run
    real = mesh_stage.read_depth

    def nearly_empty(art):
        maps = real(art)
        for d in maps.depths.values():
            keep = d[10:12, 10:12].copy()
            d[:] = 0
            d[10:12, 10:12] = keep
        return maps

    monkeypatch.setattr(mesh_stage, "read_depth", nearly_empty)
    monkeypatch.setenv("IBR_ISOLATE", "0")  # the patch lives in this process
    with pytest.raises(StageFailed) as e:
        run_pipeline(photos, wd, build_config(None, DEPTH + ("mesh.max_faces=2500",), {}), until="mesh", show_progress=False)
    assert e.value.stage == "mesh" and e.value.exit_code == 2
    assert "too little to fuse a surface" in str(e.value.cause)


def test_view_dependent_rendering_reproduces_a_source_photo(depth_run):
    import cv2

    from pipeline.core.registry import get_method

    photos, wd = depth_run
    _, arts = run_pipeline(photos, wd, build_config(None, DEPTH + ("mesh.max_faces=20000",), {}), until="mesh", show_progress=False)
    arts = dict(arts)
    ulr = get_method("mesh").load_renderer(arts)
    cams = read_sfm(arts["sfm"]).cameras_by_name
    cam = cams["view_005.png"]  # a training view: the ULR blend should return its own photo
    photo = cv2.cvtColor(cv2.imread(str(arts["sfm"].file("images/view_005.png"))), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    res = ulr.render(cam)
    hit = res.alpha > 0.5
    assert hit.mean() > 0.3
    err_ulr = np.abs(res.rgb[hit] - photo[hit]).mean()
    ulr.blend = "baked"
    err_baked = np.abs(ulr.render(cam).rgb[hit] - photo[hit]).mean()
    assert err_ulr < 0.6 * err_baked, (err_ulr, err_baked)


def test_textured_glb_and_baked_texture_rendering(depth_run):
    import cv2
    import trimesh

    from pipeline.core.registry import get_method

    photos, wd = depth_run
    # On the TSDF surface: the Poisson fill (tested below) closes the objects' backs and
    # undersides, which no photo sees, so its atlases have 65-70 % of texels seen instead.
    sets = DEPTH + ("mesh.max_faces=20000", "mesh.atlas_faces=4000", "mesh.texture_size=512", "mesh.blend=baked", "mesh.fill_holes=off")
    _, arts = run_pipeline(photos, wd, build_config(None, sets, {}), until="mesh", show_progress=False)
    arts = dict(arts)
    info = arts["mesh"].data
    assert 3000 < info["textured_faces"] <= 4000, "the textured copy is decimated to atlas_faces"
    assert info["texels_seen"] > 0.7, info
    glb = trimesh.load(arts["mesh"].file("mesh.glb"), force="mesh")
    assert len(glb.faces) == info["textured_faces"]
    assert glb.visual.uv.shape == (len(glb.vertices), 2)
    assert glb.visual.material.baseColorTexture.size == (512, 512)
    baked = get_method("mesh").load_renderer(arts)
    assert baked.texture is not None
    cams = read_sfm(arts["sfm"]).cameras_by_name
    photo = cv2.cvtColor(cv2.imread(str(arts["sfm"].file("images/view_005.png"))), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    res = baked.render(cams["view_005.png"])
    hit = res.alpha > 0.5
    assert hit.mean() > 0.3
    err = np.abs(res.rgb[hit] - photo[hit]).mean()
    flat = np.abs(photo[hit].mean(axis=0) - photo[hit]).mean()
    assert err < 0.6 * flat, (err, flat)  # the texture carries the photo's detail, not a flat colour


# -- Poisson hole filling -----------------------------------------------------------


def _plane_with_hole(hole_depth: float):
    """A 2 x 2 grid of the plane z = 2 facing two cameras at the origin side, with a
    0.6 x 0.6 hole in the middle, and depth maps of it: the hole has no depth where
    hole_depth is 0, else the depth maps see a surface at hole_depth through it."""
    from pipeline.io.o3d import import_open3d

    o3d = import_open3d()

    from pipeline.geometry.camera import Camera, intrinsics

    n = 81
    xs = np.linspace(-1, 1, n)
    X, Y = np.meshgrid(xs, xs)
    V = np.stack([X.ravel(), Y.ravel(), np.full(n * n, 2.0)], 1)
    in_hole = (np.abs(X) < 0.3) & (np.abs(Y) < 0.3)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            if in_hole.ravel()[[a, b, c, d]].any():
                continue
            faces += [[a, c, b], [b, c, d]]  # normals towards -z, the cameras
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(np.array(faces)))
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.full((n * n, 3), 0.5))
    cams, depths = {}, {}
    for k, cx in enumerate((-0.1, 0.1)):
        cam = Camera(intrinsics(60.0, 60.0, 40.0, 40.0), np.eye(3), np.array([-cx, 0.0, 0.0]), 80, 80, f"v{k}")
        j, i = np.meshgrid(np.arange(80) + 0.5, np.arange(80) + 0.5)
        x = (j - 40.0) / 60.0 * 2.0 + cx
        y = (i - 40.0) / 60.0 * 2.0
        hole = (np.abs(x) < 0.3) & (np.abs(y) < 0.3)
        d = np.where(hole, hole_depth, 2.0).astype(np.float32)
        cams[cam.name], depths[cam.name] = cam, d
    return mesh, cams, depths


def _depth_at_hole_centre(mesh) -> float:
    from pipeline.io.o3d import import_open3d

    o3d = import_open3d()

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    ray = o3d.core.Tensor([[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]], o3d.core.float32)
    return float(scene.cast_rays(ray)["t_hit"].numpy()[0])


def test_poisson_fill_closes_a_hole_that_no_depth_map_saw_into():
    from pipeline.methods.mesh.stage import fill_holes

    mesh, cams, depths = _plane_with_hole(hole_depth=0.0)
    assert not np.isfinite(_depth_at_hole_centre(mesh)), "the input has a hole"
    filled = fill_holes(mesh, cams, depths, octree_depth=7, max_gap=0.5)
    assert _depth_at_hole_centre(filled) == pytest.approx(2.0, abs=0.02)


def test_poisson_fill_is_carved_where_the_depth_maps_see_through_the_hole():
    from pipeline.methods.mesh.stage import fill_holes

    mesh, cams, depths = _plane_with_hole(hole_depth=4.0)  # a real opening: a wall behind it
    filled = fill_holes(mesh, cams, depths, octree_depth=7, max_gap=0.5)
    assert not np.isfinite(_depth_at_hole_centre(filled))
    # the plane itself survives the carving
    assert len(filled.triangles) > 0.5 * len(mesh.triangles)


def test_poisson_fill_is_trimmed_to_the_largest_gap():
    from pipeline.methods.mesh.stage import fill_holes

    mesh, cams, depths = _plane_with_hole(hole_depth=0.0)
    filled = fill_holes(mesh, cams, depths, octree_depth=7, max_gap=0.1)  # the hole's centre is 0.3 from the rim
    assert not np.isfinite(_depth_at_hole_centre(filled))
    V = np.asarray(filled.vertices)
    assert np.abs(V).max(axis=0)[:2].max() < 1.15, "no Poisson surface far outside the fused plane"


def test_pixels_that_miss_the_mesh_show_the_photos_on_the_backdrop():
    from pipeline.geometry.camera import Camera, intrinsics, look_at
    from pipeline.render import BACKGROUND
    from pipeline.methods.mesh.render import MeshRenderer

    eye = np.array([0.0, 0.0, -5.0])
    R = look_at(eye, np.zeros(3), np.array([0.0, -1.0, 0.0]))
    cam = Camera(intrinsics(40.0, 40.0, 20.0, 15.0), R, -R @ eye, 40, 30)
    square = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    photo = np.zeros((30, 40, 3), np.float32)
    photo[:, :20] = (1.0, 0.0, 0.0)
    photo[:, 20:] = (0.0, 0.0, 1.0)
    grey = np.full((4, 3), 0.5)
    on = MeshRenderer(square, faces, grey, "ulr", [(cam, photo)], radius=1.0, backdrop=True).render(cam)
    off = MeshRenderer(square, faces, grey, "ulr", [(cam, photo)], radius=1.0, backdrop=False).render(cam)
    corner = (slice(0, 5), slice(0, 5))  # off the square, the top-left of the frame
    assert (off.alpha[corner] == 0).all() and np.allclose(off.rgb[corner], BACKGROUND)
    assert (on.alpha[corner] == 1).all() and np.allclose(on.rgb[corner], (1.0, 0.0, 0.0), atol=1e-3)
    assert np.allclose(on.rgb[0:5, 35:40], (0.0, 0.0, 1.0), atol=1e-3)
    assert (on.alpha == 1).all(), "the camera is inside the backdrop: every ray leaves it"
    assert (on.depth[corner] > 5.0).all(), "the backdrop lies beyond the mesh"


def test_a_photo_does_not_colour_backdrop_that_the_mesh_hides_from_it():
    from pipeline.geometry.camera import Camera, intrinsics, look_at
    from pipeline.geometry.raycast import cast_rays
    from pipeline.methods.mesh.render import MeshRenderer

    def cam_at(eye):
        eye = np.asarray(eye, float)
        R = look_at(eye, np.zeros(3), np.array([0.0, -1.0, 0.0]))
        return Camera(intrinsics(40.0, 40.0, 20.0, 15.0), R, -R @ eye, 40, 30)

    target, source = cam_at((0.0, 0.0, -5.0)), cam_at((2.0, 0.0, -4.6))
    square = np.array([[-0.5, -0.5, 0.0], [0.5, -0.5, 0.0], [0.5, 0.5, 0.0], [-0.5, 0.5, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    proxy = MeshRenderer(square, faces, np.full((4, 3), 0.5), "ulr", [(source, np.zeros((30, 40, 3), np.float32))],
                      radius=1.0, backdrop=True)
    hits_source = np.isfinite(cast_rays(proxy.scene, source)[0]).reshape(30, 40)
    photo = np.where(hits_source[..., None], (0.0, 1.0, 0.0), (1.0, 0.0, 0.0)).astype(np.float32)
    proxy = MeshRenderer(square, faces, np.full((4, 3), 0.5), "ulr", [(source, photo)], radius=1.0, backdrop=True)
    out = proxy.render(target)
    backdrop = ~np.isfinite(cast_rays(proxy.scene, target)[0]).reshape(30, 40) & (out.alpha > 0)
    assert backdrop.sum() > 100
    assert (out.rgb[backdrop][:, 1] < 0.5).all(), "the square's colour must not reach the backdrop"
    assert (out.alpha == 0).any(), "backdrop behind the square from the only photo stays empty"
