"""Rendering trained Gaussians with the training rasterizer (rasterize.py)."""

from __future__ import annotations

import numpy as np
import torch

from ...geometry.camera import Camera
from ...render import BACKGROUND, RenderResult


class GaussianRenderer:
    """Trained Gaussians (model.py's parameter dict: means, quats, log_scales,
    opacity_logits, sh0, shN) rendered by `rasterization`; splats nearer the camera than
    `near` (scene units) are culled."""

    def __init__(self, gaussians: dict[str, torch.Tensor], sh_degree: int, near: float, backend: str = "auto", background=BACKGROUND):
        self.means = gaussians["means"].float().contiguous()
        self.quats = gaussians["quats"].float().contiguous()
        self.scales = torch.exp(gaussians["log_scales"].float()).contiguous()
        self.opacities = torch.sigmoid(gaussians["opacity_logits"].float()).contiguous()
        self.coeffs = torch.cat([gaussians["sh0"], gaussians["shN"]], 1).float().contiguous()
        self.sh_degree = sh_degree
        self.near = near
        self.backend = backend
        self.background = torch.as_tensor(np.asarray(background, np.float32))
        from .rasterize import resolve_backend

        if resolve_backend(backend) == "gsplat":  # gsplat renders on the GPU
            dev = torch.device("cuda")
            self.means, self.quats, self.scales = self.means.to(dev), self.quats.to(dev), self.scales.to(dev)
            self.opacities, self.coeffs = self.opacities.to(dev), self.coeffs.to(dev)

    @torch.no_grad()
    def render(self, camera: Camera) -> RenderResult:
        from .rasterize import rasterization

        dev = self.means.device
        viewmat = torch.from_numpy(camera.world_to_camera.astype(np.float32)).to(dev)
        K = torch.from_numpy(camera.K.astype(np.float32)).to(dev)
        image, alpha, info = rasterization(
            self.means, self.quats, self.scales, self.opacities, self.coeffs, viewmat, K,
            camera.width, camera.height, sh_degree=self.sh_degree, background=self.background.to(dev),
            near=self.near, backend=self.backend,
        )
        rgb = image.clamp(0, 1).cpu().numpy().astype(np.float32)
        a = alpha.cpu().numpy().astype(np.float32)
        depth = np.zeros(a.shape, np.float32)
        if info.get("depth_sum") is not None:  # expected z where the splats are mostly opaque
            covered = a > 0.5
            depth[covered] = info["depth_sum"][covered] / a[covered]
        return RenderResult(rgb, a, depth)
