"""A dense pure-torch rasterizer: the specification the CPU kernels are tested against.

Every pixel against every Gaussian (O(N * H * W) memory): for tiny scenes only. It makes
the same decisions as the kernels (the pixels of each Gaussian's box, alpha cap and
cut-off, the transmittance stop) and autograd gives its exact gradients.
"""

from __future__ import annotations

import torch

from .raster_cpu import ALPHA_MAX, ALPHA_MIN, T_MIN


def composite_reference(means2d, conics, colors, opacities, background, extents, depths, width, height):
    """Same inputs and outputs as pipeline.methods.gs.rasterize.composite_cpu, with extents (N, 2)
    and depths (N,) in place of the tile bins."""
    order = torch.argsort(depths.detach(), stable=True)
    order = order[extents[order, 0] > 0]
    m, con, col, op, ext = means2d[order], conics[order], colors[order], opacities[order], extents[order]
    ys, xs = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    pu = (xs.reshape(-1) + 0.5).to(m.dtype)
    pv = (ys.reshape(-1) + 0.5).to(m.dtype)
    with torch.no_grad():  # pixel centres inside each Gaussian's box
        member = ((pu[:, None] - m[None, :, 0]).abs() <= ext[None, :, 0]) & ((pv[:, None] - m[None, :, 1]).abs() <= ext[None, :, 1])
    dx = m[None, :, 0] - pu[:, None]
    dy = m[None, :, 1] - pv[:, None]
    sigma = 0.5 * (con[None, :, 0] * dx * dx + con[None, :, 2] * dy * dy) + con[None, :, 1] * dx * dy
    alpha = torch.clamp(op[None] * torch.exp(-sigma), max=ALPHA_MAX)
    use = member & (sigma >= 0) & (alpha >= ALPHA_MIN)
    alpha = torch.where(use, alpha, torch.zeros_like(alpha))
    with torch.no_grad():
        # The kernel stops before the first Gaussian that would take T below T_MIN.
        keep = torch.cumprod(1.0 - alpha, dim=1) >= T_MIN
    alpha = torch.where(keep, alpha, torch.zeros_like(alpha))
    T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1]], dim=1), dim=1)
    w = alpha * T
    t_final = T[:, -1] * (1.0 - alpha[:, -1]) if alpha.shape[1] else torch.ones(pu.shape[0], dtype=m.dtype)
    image = w @ col + t_final[:, None] * background[None]
    return image.reshape(height, width, 3), (1.0 - t_final).reshape(height, width)
