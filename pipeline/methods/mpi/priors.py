"""The priors on an MPI's alpha during the fit, with their gradient in one numba pass.

For planes a (D, H, W) in [0, 1]:

    priors(a) = lambda_tv (mean |a[d, y+1, x] - a[d, y, x]| + mean |a[d, y, x+1] - a[d, y, x]|)
              + lambda_sparsity mean a (1 - a)

the total variation (each plane apart: smooth layers, no speckle) and a sparsity term that
is 0 where alpha is 0 or 1 (a pixel's opacity on few planes, no fog). Written with torch
ops, autograd takes about fifteen passes over the stack, each bound by memory; the kernel
reads it once and writes the gradient once. |d| has the subgradient sign(d), 0 at ties.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange


@njit(cache=True, parallel=True, fastmath=False)
def _priors_and_gradient(a, w_down, w_across, w_sparse, grad):
    """Fill grad (D, H, W) with d priors / d a and return the per-plane (D,) values, for
    weights already divided by the counts their means run over."""
    D, H, W = a.shape
    values = np.zeros(D)
    for d in prange(D):
        s = 0.0
        for y in range(H):
            for x in range(W):
                v = a[d, y, x]
                s += w_sparse * v * (1.0 - v)
                g = w_sparse * (1.0 - 2.0 * v)
                if y + 1 < H:
                    t = a[d, y + 1, x] - v
                    s += w_down * abs(t)
                    g -= w_down * np.sign(t)
                if y > 0:
                    g += w_down * np.sign(v - a[d, y - 1, x])
                if x + 1 < W:
                    t = a[d, y, x + 1] - v
                    s += w_across * abs(t)
                    g -= w_across * np.sign(t)
                if x > 0:
                    g += w_across * np.sign(v - a[d, y, x - 1])
                grad[d, y, x] = g
        values[d] = s
    return values


class _AlphaPriors(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a: torch.Tensor, lambda_tv: float, lambda_sparsity: float) -> torch.Tensor:
        D, H, W = a.shape
        x = a.detach().contiguous().numpy()
        grad = np.empty_like(x)
        values = _priors_and_gradient(x, lambda_tv / max(1, D * (H - 1) * W), lambda_tv / max(1, D * H * (W - 1)),
                                      lambda_sparsity / max(1, a.numel()), grad)
        ctx.save_for_backward(torch.from_numpy(grad))
        return torch.tensor(float(values.sum()), dtype=a.dtype)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        (grad,) = ctx.saved_tensors
        return grad * grad_out, None, None


def alpha_priors(a: torch.Tensor, lambda_tv: float, lambda_sparsity: float) -> torch.Tensor:
    """The scalar priors on the alpha of (D, H, W) planes (a CPU tensor in [0, 1]; the
    module's docstring), differentiable in `a`."""
    return _AlphaPriors.apply(a, lambda_tv, lambda_sparsity)
