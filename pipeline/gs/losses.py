"""Image losses for training: L1 and SSIM with a separable 11x11 Gaussian window."""

from __future__ import annotations

from functools import lru_cache

import torch
import torch.nn.functional as F

WINDOW = 11
SIGMA = 1.5


@lru_cache(maxsize=8)
def _kernel_1d(dtype: torch.dtype) -> torch.Tensor:
    x = torch.arange(WINDOW, dtype=torch.float64) - WINDOW // 2
    g = torch.exp(-(x * x) / (2 * SIGMA * SIGMA))
    return (g / g.sum()).to(dtype)


def _blur(x: torch.Tensor) -> torch.Tensor:
    """Gaussian blur of (B, C, H, W) with zero padding ("same" size, as the Inria loss)."""
    c = x.shape[1]
    k = _kernel_1d(x.dtype)
    x = F.conv2d(x, k.view(1, 1, 1, -1).expand(c, 1, 1, WINDOW), padding=(0, WINDOW // 2), groups=c)
    return F.conv2d(x, k.view(1, 1, -1, 1).expand(c, 1, WINDOW, 1), padding=(WINDOW // 2, 0), groups=c)


def ssim(img: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two (H, W, 3) images in [0, 1] (C1 = 0.01^2, C2 = 0.03^2)."""
    x = img.permute(2, 0, 1)[None]
    y = ref.permute(2, 0, 1)[None]
    stats = _blur(torch.cat([x, y, x * x, y * y, x * y], dim=1))
    mx, my, exx, eyy, exy = stats.split(3, dim=1)
    vx, vy, cxy = exx - mx * mx, eyy - my * my, exy - mx * my
    c1, c2 = 0.01**2, 0.03**2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s.mean()


def training_loss(img: torch.Tensor, ref: torch.Tensor, lambda_dssim: float) -> torch.Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM), as Kerbl et al. 2023 (lambda = 0.2)."""
    l1 = (img - ref).abs().mean()
    if lambda_dssim <= 0:
        return l1
    return (1.0 - lambda_dssim) * l1 + lambda_dssim * (1.0 - ssim(img, ref))
