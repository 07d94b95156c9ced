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


@njit(cache=True, parallel=True)
def _warp_forward(colour, alpha, grid, out_colour, out_alpha):
    D, _, H, W = colour.shape
    h, w = grid.shape[1], grid.shape[2]
    for i in prange(D):
        for y in range(h):
            for x in range(w):
                fx = (grid[i, y, x, 0] + 1.0) * 0.5 * W - 0.5
                fy = (grid[i, y, x, 1] + 1.0) * 0.5 * H - 0.5
                x0, y0 = math.floor(fx), math.floor(fy)
                ax, ay = fx - x0, fy - y0
                c0 = c1 = c2 = a = 0.0
                for dy in range(2):
                    yy = y0 + dy
                    if yy < 0 or yy >= H:
                        continue
                    wy = ay if dy else 1.0 - ay
                    for dx in range(2):
                        xx = x0 + dx
                        if xx < 0 or xx >= W:
                            continue
                        wt = wy * (ax if dx else 1.0 - ax)
                        c0 += wt * colour[i, 0, yy, xx]
                        c1 += wt * colour[i, 1, yy, xx]
                        c2 += wt * colour[i, 2, yy, xx]
                        a += wt * alpha[i, yy, xx]
                out_colour[i, 0, y, x] = c0
                out_colour[i, 1, y, x] = c1
                out_colour[i, 2, y, x] = c2
                out_alpha[i, y, x] = a


@njit(cache=True, parallel=True)
def _warp_backward(grad_colour, grad_alpha, grid, plane_grad_colour, plane_grad_alpha):
    D, _, H, W = plane_grad_colour.shape
    h, w = grid.shape[1], grid.shape[2]
    for i in prange(D):
        plane_grad_colour[i] = 0.0
        plane_grad_alpha[i] = 0.0
        for y in range(h):
            for x in range(w):
                fx = (grid[i, y, x, 0] + 1.0) * 0.5 * W - 0.5
                fy = (grid[i, y, x, 1] + 1.0) * 0.5 * H - 0.5
                x0, y0 = math.floor(fx), math.floor(fy)
                ax, ay = fx - x0, fy - y0
                g0, g1, g2 = grad_colour[i, 0, y, x], grad_colour[i, 1, y, x], grad_colour[i, 2, y, x]
                ga = grad_alpha[i, y, x]
                for dy in range(2):
                    yy = y0 + dy
                    if yy < 0 or yy >= H:
                        continue
                    wy = ay if dy else 1.0 - ay
                    for dx in range(2):
                        xx = x0 + dx
                        if xx < 0 or xx >= W:
                            continue
                        wt = wy * (ax if dx else 1.0 - ax)
                        plane_grad_colour[i, 0, yy, xx] += wt * g0
                        plane_grad_colour[i, 1, yy, xx] += wt * g1
                        plane_grad_colour[i, 2, yy, xx] += wt * g2
                        plane_grad_alpha[i, yy, xx] += wt * ga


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
        # an output autograd did not use (None) has no gradient: zeros of its shape
        gc = torch.zeros((D, 3) + tuple(g.shape[1:3])) if grad_colour is None else grad_colour.contiguous()
        ga = torch.zeros((D,) + tuple(g.shape[1:3])) if grad_alpha is None else grad_alpha.contiguous()
        pc = torch.empty((D, 3, H, W), dtype=torch.float32)
        pa = torch.empty((D, H, W), dtype=torch.float32)
        _warp_backward(gc.numpy(), ga.numpy(), g.numpy(), pc.numpy(), pa.numpy())
        return pc, pa, None


def warp(colour: torch.Tensor, alpha: torch.Tensor, grid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Planes colour (D, 3, H, W) and alpha (D, H, W) (float32 CPU tensors) sampled at the
    (D, h, w, 2) grid_sample coordinates `grid` (fit._grid's): ((D, 3, h, w), (D, h, w)),
    differentiable in colour and alpha (not in the grid)."""
    return _Warp.apply(colour, alpha, grid)
