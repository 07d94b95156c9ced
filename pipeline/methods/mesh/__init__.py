"""mesh: TSDF fusion of the depth maps into one surface, Poisson hole filling and a baked
UV texture (stage.py, texture.py), rendered view-dependently from the photos by
unstructured lumigraph blending (render.py, ulr_kernel.py) or with the baked texture."""

from __future__ import annotations

import numpy as np

from ...core.stage import Method
from .stage import STAGE


def load(artifacts):
    from ...render import background_rgb
    from ...render.empty import with_empty_extended
    from ...stages.ingest import read_manifest
    from ...stages.sfm import read_sfm
    from ...stages.split import read_split
    from .render import MeshRenderer
    from .stage import read_mesh

    params = STAGE.params_of(artifacts["mesh"])
    mesh = read_mesh(artifacts["mesh"], with_atlas=params.blend == "baked")
    sfm = read_sfm(artifacts["sfm"])
    detected = read_manifest(artifacts["ingest"]).background
    background = background_rgb(params.background, detected)
    if params.blend == "baked" and mesh.texture is not None:
        grey = np.full((len(mesh.atlas_vertices), 3), 0.5, np.float32)
        renderer = MeshRenderer(mesh.atlas_vertices, mesh.atlas_faces, grey, "baked", [], sfm.radius, uvs=mesh.uvs,
                                texture=mesh.texture, background=background)
    else:
        sources = sfm.views(read_split(artifacts["split"]).train, max_size=params.photo_max_size) if params.blend == "ulr" else []
        renderer = MeshRenderer(mesh.vertices, mesh.faces, mesh.colors, params.blend, sources, sfm.radius,
                                backdrop=params.backdrop, background=background)
    return with_empty_extended(renderer, params.background, detected)


def preview(artifacts):
    from ...core.stage import Preview
    from .stage import read_mesh

    mesh = read_mesh(artifacts["mesh"], with_atlas=False)
    colors = np.clip(mesh.colors * 255, 0, 255).astype(np.uint8) if len(mesh.colors) else np.full((len(mesh.vertices), 3), 160, np.uint8)
    return Preview(mesh=(mesh.vertices, mesh.faces, colors))


METHOD = Method(
    name="mesh",
    proxy=STAGE,
    load=load,
    renderer_version="8",
    render_inputs=("sfm", "split", "ingest"),
    help="fused mesh (TSDF + Poisson) with view-dependent texture mapping from the photos",
    preview=preview,
)
