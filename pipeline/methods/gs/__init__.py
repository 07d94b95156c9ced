"""gs: 3D Gaussian Splatting (Kerbl et al. 2023). The stage (stage.py) trains with train.py
on this project's CPU rasterizer (rasterize.py over the C++ kernels of raster_cpp.py and
kernels/, the numba fallback raster_cpu.py, the dense torch reference reference.py) or
gsplat on CUDA; render.py draws the trained Gaussians."""

from __future__ import annotations

from ...core.stage import Method
from .stage import STAGE


def load(artifacts):
    from ...stages.sfm import read_sfm
    from .model import read_ply
    from .render import GaussianRenderer
    from .stage import read_report

    gaussians, degree = read_ply(artifacts["gaussians"].file("point_cloud.ply"))
    backend = STAGE.params_of(artifacts["gaussians"]).backend
    background = read_report(artifacts["gaussians"])["background"]
    return GaussianRenderer(gaussians, degree, 0.02 * 1.1 * read_sfm(artifacts["sfm"]).radius, backend, background)


def preview(artifacts):
    import numpy as np

    from ...core.stage import Preview
    from .model import read_ply
    from .projection import quat_to_rotmat
    from .sh import C0

    g, _ = read_ply(artifacts["gaussians"].file("point_cloud.ply"))
    R = quat_to_rotmat(g["quats"]).numpy()
    s = np.exp(g["log_scales"].numpy())
    cov = np.einsum("nij,nj,nkj->nik", R, s * s, R)
    rgb = np.clip(g["sh0"][:, 0].numpy() * C0 + 0.5, 0, 1)
    opacity = 1.0 / (1.0 + np.exp(-g["opacity_logits"].numpy()))
    return Preview(gaussians=(g["means"].numpy(), cov, rgb, opacity[:, None]))


METHOD = Method(
    name="gs",
    proxy=STAGE,
    load=load,
    renderer_version="1",
    render_inputs=("sfm",),
    help="3D Gaussian Splatting: Gaussians trained on the photos (best quality; minutes on a CPU)",
    wants_gpu=True,
    preview=preview,
)
