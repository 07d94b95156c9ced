"""Rendering trained Gaussians with the training rasterizer (pipeline.gs.rasterize)."""

from __future__ import annotations

import json

import numpy as np
import torch

from ..camera import Camera
from . import BACKGROUND, RenderResult


class GaussianProxy:
    def __init__(self, gaussians: dict[str, torch.Tensor], sh_degree: int, near: float, backend: str = "auto"):
        self.means = gaussians["means"].float().contiguous()
        self.quats = gaussians["quats"].float().contiguous()
        self.scales = torch.exp(gaussians["log_scales"].float()).contiguous()
        self.opacities = torch.sigmoid(gaussians["opacity_logits"].float()).contiguous()
        self.coeffs = torch.cat([gaussians["sh0"], gaussians["shN"]], 1).float().contiguous()
        self.sh_degree = sh_degree
        self.near = near
        self.backend = backend
        self.background = torch.from_numpy(BACKGROUND)
        from ..gs.rasterize import resolve_backend

        if resolve_backend(backend) == "gsplat":  # gsplat renders on the GPU
            dev = torch.device("cuda")
            self.means, self.quats, self.scales = self.means.to(dev), self.quats.to(dev), self.scales.to(dev)
            self.opacities, self.coeffs = self.opacities.to(dev), self.coeffs.to(dev)

    @classmethod
    def load(cls, gaussians_artifact, sfm_artifact) -> "GaussianProxy":
        from ..gs.model import read_ply

        g, degree = read_ply(gaussians_artifact.file("point_cloud.ply"))
        radius = json.loads(sfm_artifact.file("scene.json").read_text())["radius"]
        backend = gaussians_artifact.meta.get("params", {}).get("backend", "auto")
        return cls(g, degree, 0.02 * 1.1 * radius, backend)

    @torch.no_grad()
    def render(self, camera: Camera) -> RenderResult:
        from ..gs.rasterize import rasterization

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
