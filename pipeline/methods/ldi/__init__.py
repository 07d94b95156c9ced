"""ldi: layered depth images (Shade et al. 1998) in reference cameras, built from the
filtered depth maps (stage.py, samples.py, layers.py, layer_arrays.py, depth_fill.py) and
rendered by z-buffered forward splatting of the nearest references (render.py)."""

from __future__ import annotations

from ...core.stage import Method
from .stage import STAGE


def load(artifacts):
    from ...render import background_rgb
    from ...render.empty import with_empty_extended
    from ...stages.ingest import read_manifest
    from ...stages.sfm import read_sfm
    from .render import LayeredDepthImage, LdiRenderer
    from .stage import read_ldis

    params, refs = read_ldis(artifacts["ldi"])
    ldis = [LayeredDepthImage(r.camera, r.offsets, r.depth, r.color, params.layers, r.support) for r in refs]
    detected = read_manifest(artifacts["ingest"]).background
    background = background_rgb(params.background, detected)
    return with_empty_extended(LdiRenderer(ldis, read_sfm(artifacts["sfm"]).radius, background=background), params.background, detected)


MAX_PREVIEW_POINTS = 200_000


def preview(artifacts):
    """Every layer sample of the reference LDIs as a coloured point (subsampled)."""
    import numpy as np

    from ...core.stage import Preview
    from .layer_arrays import layer_pixels
    from .stage import read_ldis

    _, refs = read_ldis(artifacts["ldi"])
    rng = np.random.default_rng(0)
    per = max(1, MAX_PREVIEW_POINTS // max(1, len(refs)))
    pts, cols = [], []
    for r in refs:
        pixel = layer_pixels(r.offsets)
        keep = rng.choice(len(pixel), min(per, len(pixel)), replace=False)
        y, x = np.divmod(pixel[keep], r.camera.width)
        pts.append(r.camera.unproject(np.stack([x + 0.5, y + 0.5], 1), r.depth[keep].astype(np.float64)))
        cols.append(r.color[keep])
    return Preview(points=(np.concatenate(pts), np.concatenate(cols)))


METHOD = Method(
    name="ldi",
    proxy=STAGE,
    load=load,
    renderer_version="15",
    render_inputs=("sfm", "ingest"),
    help="layered depth images: depth maps warped into reference views, surfaces behind the front kept as layers",
    preview=preview,
)
