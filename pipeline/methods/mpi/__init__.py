"""mpi: multiplane images (Stereo Magnification; Local Light Field Fusion): stacks of
fronto-parallel RGBA planes in reference cameras (planes.py), fitted by gradient descent
to the photos (fit.py, stage.py), rendered by homography warps and compositing (render.py).
Made for forward-facing captures: a few photos taken facing one scene."""

from __future__ import annotations

from ...core.stage import Method
from .stage import STAGE


def load(artifacts):
    from ...stages.sfm import read_sfm
    from .render import MpiRenderer
    from .stage import read_mpis

    mpis, background = read_mpis(artifacts["mpi"])
    return MpiRenderer(mpis, read_sfm(artifacts["sfm"]).radius, background=background)


def preview(artifacts):
    """Each MPI's planes as coloured points where they are opaque (subsampled)."""
    import numpy as np

    from ...core.stage import Preview
    from .stage import read_mpis

    mpis, _ = read_mpis(artifacts["mpi"])
    pts, cols = [], []
    for m in mpis:
        cam = m.grid.camera
        step = max(1, int(np.sqrt(cam.width * cam.height * len(m.planes) / 150_000)))
        for i, d in enumerate(m.grid.depths):
            plane = m.planes[i, ::step, ::step]
            ys, xs = np.nonzero(plane[..., 3] > 128)
            if len(xs):
                uv = np.stack([xs * step + 0.5, ys * step + 0.5], 1)
                pts.append(cam.unproject(uv, np.full(len(xs), d)))
                a = plane[ys, xs, 3:4].astype(np.float32) / 255
                cols.append(np.clip(plane[ys, xs, :3] / np.maximum(a, 1e-3), 0, 255).astype(np.uint8))
    if not pts:
        return Preview()
    return Preview(points=(np.concatenate(pts), np.concatenate(cols)))


METHOD = Method(
    name="mpi",
    proxy=STAGE,
    load=load,
    renderer_version="4",
    render_inputs=("sfm",),
    help="multiplane images: RGBA planes in a few reference cameras, fitted to the photos (forward-facing captures)",
    preview=preview,
)
