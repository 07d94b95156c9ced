"""mesh (first version): TSDF fusion, decimation to the face budget, GLB export, the
failure path of depth maps that cover almost nothing."""

import numpy as np
import pytest

from conftest import SMALL_DEPTH as DEPTH
from pipeline.cli import build_config, run_pipeline
from pipeline.errors import StageFailed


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
    from pipeline.colmap_io import model_points, read_model

    xyz, _, _ = model_points(read_model(arts["sfm"].file("sparse/0")))
    lo, hi = np.percentile(xyz, 1, axis=0), np.percentile(xyz, 99, axis=0)
    v = np.asarray(glb.vertices)
    inside = np.all((v > lo - 0.2 * (hi - lo)) & (v < hi + 0.2 * (hi - lo)), axis=1)
    assert inside.mean() > 0.9


def test_depth_that_covers_almost_nothing_is_a_clear_error(depth_run, monkeypatch):
    from pipeline.stages import mesh as mesh_stage

    photos, wd = depth_run
    real = mesh_stage.load_depths

    def nearly_empty(art):
        cams, depths = real(art)
        out = {}
        for n, d in depths.items():
            e = np.zeros_like(d)
            e[10:12, 10:12] = d[10:12, 10:12]
            out[n] = e
        return cams, out

    monkeypatch.setattr(mesh_stage, "load_depths", nearly_empty)
    with pytest.raises(StageFailed) as e:
        run_pipeline(photos, wd, build_config(None, DEPTH + ("mesh.max_faces=2500",), {}), until="mesh", show_progress=False)
    assert e.value.stage == "mesh" and e.value.exit_code == 2
    assert "too little to fuse a surface" in str(e.value.cause)


def test_view_dependent_rendering_reproduces_a_source_photo(depth_run):
    import cv2

    from pipeline.render import load_proxy, render
    from pipeline.camera import cameras_from_reconstruction
    from pipeline.colmap_io import read_model

    photos, wd = depth_run
    _, arts = run_pipeline(photos, wd, build_config(None, DEPTH + ("mesh.max_faces=20000",), {}), until="mesh", show_progress=False)
    arts = dict(arts)
    ulr = load_proxy("mesh", arts)
    cams = {c.name: c for c in cameras_from_reconstruction(read_model(arts["sfm"].file("sparse/0")))}
    cam = cams["view_005.png"]  # a training view: the ULR blend should return its own photo
    photo = cv2.cvtColor(cv2.imread(str(arts["sfm"].file("images/view_005.png"))), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    res = render(ulr, cam)
    hit = res.alpha > 0.5
    assert hit.mean() > 0.3
    err_ulr = np.abs(res.rgb[hit] - photo[hit]).mean()
    ulr.blend = "baked"
    err_baked = np.abs(render(ulr, cam).rgb[hit] - photo[hit]).mean()
    assert err_ulr < 0.6 * err_baked, (err_ulr, err_baked)


def test_textured_glb_and_baked_texture_rendering(depth_run):
    import cv2
    import trimesh

    from pipeline.camera import cameras_from_reconstruction
    from pipeline.colmap_io import read_model
    from pipeline.render import load_proxy, render

    photos, wd = depth_run
    sets = DEPTH + ("mesh.max_faces=20000", "mesh.atlas_faces=4000", "mesh.texture_size=512", "mesh.blend=baked")
    _, arts = run_pipeline(photos, wd, build_config(None, sets, {}), until="mesh", show_progress=False)
    arts = dict(arts)
    info = arts["mesh"].data
    assert 3000 < info["textured_faces"] <= 4000, "the textured copy is decimated to atlas_faces"
    assert info["texels_seen"] > 0.7, info
    glb = trimesh.load(arts["mesh"].file("mesh.glb"), force="mesh")
    assert len(glb.faces) == info["textured_faces"]
    assert glb.visual.uv.shape == (len(glb.vertices), 2)
    assert glb.visual.material.baseColorTexture.size == (512, 512)
    baked = load_proxy("mesh", arts)
    assert baked.texture is not None
    cams = {c.name: c for c in cameras_from_reconstruction(read_model(arts["sfm"].file("sparse/0")))}
    photo = cv2.cvtColor(cv2.imread(str(arts["sfm"].file("images/view_005.png"))), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
    res = render(baked, cams["view_005.png"])
    hit = res.alpha > 0.5
    assert hit.mean() > 0.3
    err = np.abs(res.rgb[hit] - photo[hit]).mean()
    flat = np.abs(photo[hit].mean(axis=0) - photo[hit]).mean()
    assert err < 0.6 * flat, (err, flat)  # the texture carries the photo's detail, not a flat colour
