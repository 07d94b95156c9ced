"""Front-to-back over-compositing of warped MPI planes for the fit, forward and backward
in numba: the fit's hot loop (fit.composite is the torch reference it is tested against).

For planes i = 0 (nearest) .. D-1 with colour c_i and alpha a_i at a pixel, the
transmittance before plane i is T_i = prod_{j<i} (1 - a_j) and the colour
C = sum_i T_i a_i c_i + T_D b over the background b. The gradient:

    dC/dc_i = T_i a_i,    dC/da_i = T_i (c_i - S_i),

with S_i the colour seen from just behind plane i, S_{D-1} = b and
S_{i-1} = a_i c_i + (1 - a_i) S_i, accumulated back to front (no division by 1 - a_i).
Autograd takes about ten passes over the (D, 4, h, w) stack for this; the kernels one
each way, a row of pixels at a time.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange


@njit(cache=True, parallel=True)
def _over_forward(colour, alpha, background, rgb):
    D, _, h, w = colour.shape
    for y in prange(h):
        T = np.ones(w, np.float32)
        acc = np.zeros((3, w), np.float32)
        for i in range(D):
            for x in range(w):
                wt = alpha[i, y, x] * T[x]
                acc[0, x] += wt * colour[i, 0, y, x]
                acc[1, x] += wt * colour[i, 1, y, x]
                acc[2, x] += wt * colour[i, 2, y, x]
                T[x] *= 1.0 - alpha[i, y, x]
        for c in range(3):
            for x in range(w):
                rgb[c, y, x] = acc[c, x] + T[x] * background[c]


@njit(cache=True, parallel=True)
def _over_backward(colour, alpha, background, grad_rgb, grad_colour, grad_alpha):
    D, _, h, w = colour.shape
    for y in prange(h):
        T = np.empty((D, w), np.float32)
        t = np.ones(w, np.float32)
        for i in range(D):
            for x in range(w):
                T[i, x] = t[x]
                t[x] *= 1.0 - alpha[i, y, x]
        S = np.empty((3, w), np.float32)
        for c in range(3):
            for x in range(w):
                S[c, x] = background[c]
        for i in range(D - 1, -1, -1):
            for x in range(w):
                a = alpha[i, y, x]
                Ti = T[i, x]
                g0, g1, g2 = grad_rgb[0, y, x], grad_rgb[1, y, x], grad_rgb[2, y, x]
                c0, c1, c2 = colour[i, 0, y, x], colour[i, 1, y, x], colour[i, 2, y, x]
                wt = Ti * a
                grad_colour[i, 0, y, x] = wt * g0
                grad_colour[i, 1, y, x] = wt * g1
                grad_colour[i, 2, y, x] = wt * g2
                grad_alpha[i, y, x] = Ti * ((c0 - S[0, x]) * g0 + (c1 - S[1, x]) * g1 + (c2 - S[2, x]) * g2)
                S[0, x] = a * c0 + (1.0 - a) * S[0, x]
                S[1, x] = a * c1 + (1.0 - a) * S[1, x]
                S[2, x] = a * c2 + (1.0 - a) * S[2, x]


class _Over(torch.autograd.Function):
    @staticmethod
    def forward(ctx, colour: torch.Tensor, alpha: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
        c, a = colour.detach().contiguous(), alpha.detach().contiguous()
        bg = background.detach().numpy().astype(np.float32)
        rgb = np.empty((3,) + tuple(a.shape[1:]), np.float32)
        _over_forward(c.numpy(), a.numpy(), bg, rgb)
        ctx.save_for_backward(c, a)
        ctx.background = bg
        return torch.from_numpy(rgb)

    @staticmethod
    def backward(ctx, grad_rgb: torch.Tensor):
        c, a = ctx.saved_tensors
        gc, ga = torch.empty_like(c), torch.empty_like(a)
        _over_backward(c.numpy(), a.numpy(), ctx.background, grad_rgb.contiguous().numpy(), gc.numpy(), ga.numpy())
        return gc, ga, None


def over(colour: torch.Tensor, alpha: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """(3, h, w) colour of planes colour (D, 3, h, w) and alpha (D, h, w) (float32 CPU
    tensors in [0, 1], nearest first) composited over `background` (3,): fit.composite's
    colour, differentiable in colour and alpha."""
    return _Over.apply(colour, alpha, background)
