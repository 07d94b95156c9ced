"""Bilinear warping of MPI planes into a view for the fit, forward and backward in numba:
what torch's grid_sample (bilinear, zeros padding, align_corners=False; fit._warp, the
reference it is tested against) computes, colour and alpha in one pass.

A target pixel with grid coordinates (gx, gy) in [-1, 1] samples the plane image (H, W)
at the pixel centre coordinates fx = (gx + 1) W / 2 - 1/2, fy = (gy + 1) H / 2 - 1/2: the
four texels around it weighted bilinearly, those outside the image taken as 0. The
backward pass scatters each target pixel's gradient onto the same four texels with the
same weights. Both run one plane per thread: a plane's texels are written by its own
thread alone, so the scatter needs no atomics. torch's CPU backward of grid_sample takes
several times as long, and two calls (colour, then alpha) compute the weights twice.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange


@njit(cache=True, inline="always")
def _taps(gx, gy, H, W):
    """The bilinear taps of grid coordinates (gx, gy) in an (H, W) image: the columns xa,
    xb and rows ya, yb of the four texels (clamped into the image) and their weights along
    each axis (0 for a texel outside, which the clamp then makes harmless)."""
    fx = (gx + 1.0) * 0.5 * W - 0.5
    fy = (gy + 1.0) * 0.5 * H - 0.5
    x0, y0 = math.floor(fx), math.floor(fy)
    ax, ay = fx - x0, fy - y0
    wx0 = 1.0 - ax if 0 <= x0 < W else 0.0
    wx1 = ax if 0 <= x0 + 1 < W else 0.0
    wy0 = 1.0 - ay if 0 <= y0 < H else 0.0
    wy1 = ay if 0 <= y0 + 1 < H else 0.0
    xa, xb = min(max(x0, 0), W - 1), min(max(x0 + 1, 0), W - 1)
    ya, yb = min(max(y0, 0), H - 1), min(max(y0 + 1, 0), H - 1)
    return xa, xb, ya, yb, wx0, wx1, wy0, wy1


@njit(cache=True, parallel=True)
def _warp_forward(colour, alpha, grid, out_colour, out_alpha):
    D, _, H, W = colour.shape
    h, w = grid.shape[1], grid.shape[2]
    for i in prange(D):
        for y in range(h):
            for x in range(w):
                xa, xb, ya, yb, wx0, wx1, wy0, wy1 = _taps(grid[i, y, x, 0], grid[i, y, x, 1], H, W)
                for c in range(3):
                    out_colour[i, c, y, x] = (wy0 * (wx0 * colour[i, c, ya, xa] + wx1 * colour[i, c, ya, xb])
                                              + wy1 * (wx0 * colour[i, c, yb, xa] + wx1 * colour[i, c, yb, xb]))
                out_alpha[i, y, x] = (wy0 * (wx0 * alpha[i, ya, xa] + wx1 * alpha[i, ya, xb])
                                      + wy1 * (wx0 * alpha[i, yb, xa] + wx1 * alpha[i, yb, xb]))


@njit(cache=True, parallel=True)
def _warp_backward(grad_colour, grad_alpha, grid, plane_grad_colour, plane_grad_alpha):
    D, _, H, W = plane_grad_colour.shape
    h, w = grid.shape[1], grid.shape[2]
    for i in prange(D):
        plane_grad_colour[i] = 0.0
        plane_grad_alpha[i] = 0.0
        for y in range(h):
            for x in range(w):
                xa, xb, ya, yb, wx0, wx1, wy0, wy1 = _taps(grid[i, y, x, 0], grid[i, y, x, 1], H, W)
                w00, w01, w10, w11 = wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1
                for c in range(3):
                    g = grad_colour[i, c, y, x]
                    plane_grad_colour[i, c, ya, xa] += w00 * g
                    plane_grad_colour[i, c, ya, xb] += w01 * g
                    plane_grad_colour[i, c, yb, xa] += w10 * g
                    plane_grad_colour[i, c, yb, xb] += w11 * g
                g = grad_alpha[i, y, x]
                plane_grad_alpha[i, ya, xa] += w00 * g
                plane_grad_alpha[i, ya, xb] += w01 * g
                plane_grad_alpha[i, yb, xa] += w10 * g
                plane_grad_alpha[i, yb, xb] += w11 * g


class _Warp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, colour: torch.Tensor, alpha: torch.Tensor, grid: torch.Tensor):
        c, a, g = colour.detach().contiguous(), alpha.detach().contiguous(), grid.detach().contiguous()
        D, h, w = g.shape[0], g.shape[1], g.shape[2]
        out_c = torch.empty((D, 3, h, w), dtype=torch.float32)
        out_a = torch.empty((D, h, w), dtype=torch.float32)
        _warp_forward(c.numpy(), a.numpy(), g.numpy(), out_c.numpy(), out_a.numpy())
        ctx.save_for_backward(g)
        ctx.plane_shape = tuple(a.shape)
        return out_c, out_a

    @staticmethod
    def backward(ctx, grad_colour: torch.Tensor, grad_alpha: torch.Tensor):
        (g,) = ctx.saved_tensors
        D, H, W = ctx.plane_shape
        # an output the loss does not use comes as zeros (autograd materializes them)
        pc = torch.empty((D, 3, H, W), dtype=torch.float32)
        pa = torch.empty((D, H, W), dtype=torch.float32)
        _warp_backward(grad_colour.contiguous().numpy(), grad_alpha.contiguous().numpy(), g.numpy(), pc.numpy(), pa.numpy())
        return pc, pa, None


def warp(colour: torch.Tensor, alpha: torch.Tensor, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Planes colour (D, 3, H, W) and alpha (D, H, W) (float32 CPU tensors) sampled at the
    (D, h, w, 2) grid_sample coordinates `grid` (fit._grid's): ((D, 3, h, w), (D, h, w)),
    differentiable in colour and alpha (not in the grid)."""
    return _Warp.apply(colour, alpha, grid)
