"""planar: Photo Tourism planes (Snavely, Seitz & Szeliski 2006), a plane per training
photo (stage.py) and the renderer that warps the nearest photos through them (render.py)."""

from __future__ import annotations

from ...core.stage import Method
from .stage import STAGE


def load(artifacts):
    from ...render import background_rgb
    from ...stages.ingest import read_manifest
    from ...stages.sfm import read_sfm
    from .render import PlanarRenderer, PlanarView
    from .stage import read_planes

    sfm = read_sfm(artifacts["sfm"])
    params = STAGE.params_of(artifacts["planar"])
    planes = {v["name"]: v for v in read_planes(artifacts["planar"])}
    views = [PlanarView.of(cam, planes[cam.name]["normal"], planes[cam.name]["offset"], img)
             for cam, img in sfm.iter_views(list(planes), max_size=params.photo_max_size)]
    background = background_rgb(params.background, read_manifest(artifacts["ingest"]).background)
    return PlanarRenderer(views, sfm.radius, background=background)


METHOD = Method(
    name="planar",
    proxy=STAGE,
    load=load,
    renderer_version="2",
    render_inputs=("sfm", "ingest"),
    help="Photo Tourism planes: a plane per photo, the nearest photos warped and blended (fast, flat)",
)
