"""planar: Photo Tourism planes (Snavely, Seitz & Szeliski 2006), a plane per training
photo (stage.py) and the renderer that warps the nearest photos through them (render.py;
its per-pixel pass in warp_kernel.py, the same in numpy in warp_reference.py)."""

from __future__ import annotations

from ...core.stage import Method
from .stage import STAGE


def load(artifacts):
    from ...render import background_rgb
    from ...render.empty import with_empty_extended
    from ...stages.ingest import read_manifest
    from ...stages.sfm import read_sfm
    from .render import PlanarRenderer, PlanarView
    from .stage import read_planes

    sfm = read_sfm(artifacts["sfm"])
    params = STAGE.params_of(artifacts["planar"])
    planes = {v["name"]: v for v in read_planes(artifacts["planar"])}
    views = [PlanarView.of(cam, planes[cam.name]["normal"], planes[cam.name]["offset"], img)
             for cam, img in sfm.iter_views(list(planes), max_size=params.photo_max_size)]
    detected = read_manifest(artifacts["ingest"]).background
    background = background_rgb(params.background, detected)
    return with_empty_extended(PlanarRenderer(views, sfm.radius, background=background), params.background, detected)


def preview(artifacts):
    """Each photo on its plane: fronto-parallel at the depth where its optical axis meets
    the plane (a picture of the planar proxy, not its exact quadrilateral)."""
    import numpy as np

    from ...core.stage import Preview
    from ...stages.sfm import read_sfm
    from .stage import read_planes

    sfm = read_sfm(artifacts["sfm"])
    planes = {v["name"]: v for v in read_planes(artifacts["planar"])}
    images = []
    for cam, img in sfm.iter_views(list(planes), max_size=256):
        n, d = np.asarray(planes[cam.name]["normal"]), float(planes[cam.name]["offset"])
        denom = n @ cam.forward
        if abs(denom) < 1e-9:
            continue
        depth = -(n @ cam.center + d) / denom
        if depth <= 0:
            continue
        c2w = cam.camera_to_world.copy()
        c2w[:3, 3] = cam.center + depth * cam.forward
        images.append((np.clip(img * 255, 0, 255).astype(np.uint8), c2w, cam.width * depth / cam.K[0, 0], cam.height * depth / cam.K[1, 1]))
    return Preview(images=images)


METHOD = Method(
    name="planar",
    proxy=STAGE,
    load=load,
    renderer_version="4",
    render_inputs=("sfm", "ingest"),
    help="Photo Tourism planes: a plane per photo, the nearest photos warped and blended (fast, flat)",
    preview=preview,
)
