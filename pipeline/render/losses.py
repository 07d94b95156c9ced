"""Image losses for training: L1 and SSIM with a separable 11x11 Gaussian window."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit, prange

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


C1 = 0.01**2
C2 = 0.03**2


def ssim_autograd(img: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two (H, W, 3) images in [0, 1], differentiated by autograd (the
    reference for `ssim`)."""
    x = img.permute(2, 0, 1)[None]
    y = ref.permute(2, 0, 1)[None]
    stats = _blur(torch.cat([x, y, x * x, y * y, x * y], dim=1))
    mx, my, exx, eyy, exy = stats.split(3, dim=1)
    vx, vy, cxy = exx - mx * mx, eyy - my * my, exy - mx * my
    s = ((2 * mx * my + C1) * (2 * cxy + C2)) / ((mx * mx + my * my + C1) * (vx + vy + C2))
    return s.mean()


def _blur_hwc(x: torch.Tensor) -> torch.Tensor:
    """Gaussian blur of (H, W, C) with zero padding, as `_blur`. On the CPU through OpenCV's
    separable filter, several times faster than torch's grouped convolutions on images of a
    megapixel or more (the SSIM of a 1600 px training view was a quarter of each step)."""
    if x.device.type != "cpu" or x.dtype not in (torch.float32, torch.float64) or x.requires_grad:
        return _blur(x.permute(2, 0, 1)[None])[0].permute(1, 2, 0)
    import cv2

    k = _kernel_1d(x.dtype).numpy()
    a = x.detach().contiguous().numpy()
    out = cv2.sepFilter2D(a, -1, k, k, borderType=cv2.BORDER_CONSTANT)
    return torch.from_numpy(out.reshape(a.shape))


# -- SSIM's per-pixel algebra, fused (CPU) ----------------------------------------------
# On the CPU the maps between the blurs are computed by these kernels in one pass over the
# pixels each, instead of about twenty full-image torch operations forward and as many
# backward (they cost as much as the blurs on a 960x720 view).


@njit(cache=True, parallel=True, fastmath=False)
def _moments(x, y, out):
    """out (H, W, 15) = [x, y, x^2, y^2, x y] of (H, W, 3) images, the maps SSIM blurs."""
    H, W, _ = x.shape
    for i in prange(H):
        for j in range(W):
            for c in range(3):
                a = x[i, j, c]
                b = y[i, j, c]
                out[i, j, c] = a
                out[i, j, 3 + c] = b
                out[i, j, 6 + c] = a * a
                out[i, j, 9 + c] = b * b
                out[i, j, 12 + c] = a * b


@njit(cache=True, inline="always")
def _ssim_terms(stats, i, j, c):
    """SSIM = A B / (C D) at pixel (i, j), channel c, from the blurred moments (H, W, 15)
    [x, y, x^2, y^2, x y]; returns (mx, my, A, B, C, D), as _SSIM's torch path."""
    mx = stats[i, j, c]
    my = stats[i, j, 3 + c]
    A = 2 * mx * my + C1
    B = 2 * (stats[i, j, 12 + c] - mx * my) + C2
    C = mx * mx + my * my + C1
    D = (stats[i, j, 6 + c] - mx * mx) + (stats[i, j, 9 + c] - my * my) + C2
    return mx, my, A, B, C, D


@njit(cache=True, parallel=True, fastmath=False)
def _ssim_map_sum(stats):
    """Sum over pixels and channels of the SSIM map from the blurred moments (H, W, 15)."""
    H, W, _ = stats.shape
    rows = np.zeros(H)
    for i in prange(H):
        acc = 0.0
        for j in range(W):
            for c in range(3):
                _, _, A, B, C, D = _ssim_terms(stats, i, j, c)
                acc += A * B / (C * D)
        rows[i] = acc
    return rows.sum()


@njit(cache=True, parallel=True, fastmath=False)
def _ssim_grad_maps(stats, g, out):
    """out (H, W, 9) = g x [dS/dmx, dS/dexx, dS/dexy] per channel: the maps whose blurs
    give SSIM's gradient (g: the upstream gradient over the number of map entries)."""
    H, W, _ = stats.shape
    for i in prange(H):
        for j in range(W):
            for c in range(3):
                mx, my, A, B, C, D = _ssim_terms(stats, i, j, c)
                CD = C * D
                S = A * B / CD
                out[i, j, c] = g * ((2 * my * (B - A)) / CD - 2 * mx * S / C + 2 * mx * S / D)
                out[i, j, 3 + c] = g * (-S / D)
                out[i, j, 6 + c] = g * (2 * A / CD)


@njit(cache=True, parallel=True, fastmath=False)
def _ssim_grad(blurred, x, y, out):
    """out (H, W, 3) = d_mx + 2 x d_exx + y d_exy from the blurred gradient maps (H, W, 9)."""
    H, W, _ = x.shape
    for i in prange(H):
        for j in range(W):
            for c in range(3):
                out[i, j, c] = blurred[i, j, c] + 2 * x[i, j, c] * blurred[i, j, 3 + c] + y[i, j, c] * blurred[i, j, 6 + c]


def _fused(t: torch.Tensor) -> bool:
    return t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)


class _SSIM(torch.autograd.Function):
    """SSIM with a hand-written backward: one blur of 15 maps forward, one of 9 backward
    (autograd would blur the 15 maps' gradients and keep every intermediate). Maps are kept
    (H, W, C), the layout of the rendered images; on the CPU the algebra between the blurs
    is fused (the kernels above), elsewhere it is torch's."""

    @staticmethod
    def forward(ctx, img, ref):
        x, y = img, ref
        if _fused(x) and x.dtype == y.dtype:
            xn, yn = x.detach().contiguous().numpy(), y.detach().contiguous().numpy()
            moments = np.empty((*xn.shape[:2], 15), xn.dtype)
            _moments(xn, yn, moments)
            stats = _blur_hwc(torch.from_numpy(moments))
            ctx.save_for_backward(x, y, stats)
            ctx.fused = True
            return torch.tensor(_ssim_map_sum(stats.numpy()) / x.numel(), dtype=x.dtype)
        ctx.fused = False
        mx, my, exx, eyy, exy = _blur_hwc(torch.cat([x, y, x * x, y * y, x * y], dim=2)).split(3, dim=2)
        A = 2 * mx * my + C1
        B = 2 * (exy - mx * my) + C2
        C = mx * mx + my * my + C1
        D = (exx - mx * mx) + (eyy - my * my) + C2
        CD = C * D
        S = A * B / CD
        ctx.save_for_backward(x, y, mx, my, A, B, C, D, S)
        return S.mean()

    @staticmethod
    def backward(ctx, grad):
        if ctx.fused:
            x, y, stats = ctx.saved_tensors
            sn = stats.numpy()
            maps = np.empty((*sn.shape[:2], 9), sn.dtype)
            _ssim_grad_maps(sn, float(grad) / x.numel(), maps)
            blurred = _blur_hwc(torch.from_numpy(maps)).numpy()
            out = np.empty(x.shape, sn.dtype)
            _ssim_grad(blurred, x.detach().contiguous().numpy(), y.detach().contiguous().numpy(), out)
            return torch.from_numpy(out), None
        x, y, mx, my, A, B, C, D, S = ctx.saved_tensors
        g = grad / S.numel()
        CD = C * D
        d_mx = (2 * my * (B - A)) / CD - 2 * mx * S / C + 2 * mx * S / D
        d_exx = -S / D
        d_exy = 2 * A / CD
        bm, be, bxy = _blur_hwc(torch.cat([d_mx, d_exx, d_exy], dim=2) * g).split(3, dim=2)
        return bm + 2 * x * be + y * bxy, None


def ssim(img: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of two (H, W, 3) images in [0, 1] (11x11 Gaussian window, sigma 1.5, zero
    padding, C1 = 0.01^2, C2 = 0.03^2); differentiable in `img` only."""
    return _SSIM.apply(img, ref)


def training_loss(img: torch.Tensor, ref: torch.Tensor, lambda_dssim: float) -> torch.Tensor:
    """(1 - lambda) L1 + lambda (1 - SSIM), as Kerbl et al. 2023 (lambda = 0.2)."""
    l1 = (img - ref).abs().mean()
    if lambda_dssim <= 0:
        return l1
    return (1.0 - lambda_dssim) * l1 + lambda_dssim * (1.0 - ssim(img, ref))
