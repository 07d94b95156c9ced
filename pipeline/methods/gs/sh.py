"""Real spherical harmonics up to degree 3, as in the Inria 3DGS code.

Coefficients are (N, K, 3) with K = (degree + 1)^2; colour = SH(dir) + 0.5, clamped at 0.
"""

from __future__ import annotations

import torch

C0 = 0.28209479177387814
C1 = 0.4886025119029199
C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def num_sh_bases(degree: int) -> int:
    return (degree + 1) ** 2


def rgb_to_sh(rgb: torch.Tensor) -> torch.Tensor:
    """DC coefficient whose colour is `rgb` (values in [0, 1])."""
    return (rgb - 0.5) / C0


def sh_to_rgb(dc: torch.Tensor) -> torch.Tensor:
    return dc * C0 + 0.5


def sh_basis(degree: int, dirs: torch.Tensor) -> torch.Tensor:
    """(N, (degree+1)^2) real SH basis functions of unit directions dirs (N, 3)."""
    x, y, z = dirs[:, 0], dirs[:, 1], dirs[:, 2]
    cols = [torch.full_like(x, C0)]
    if degree >= 1:
        cols += [-C1 * y, C1 * z, -C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        cols += [C2[0] * xy, C2[1] * yz, C2[2] * (2.0 * zz - xx - yy), C2[3] * xz, C2[4] * (xx - yy)]
    if degree >= 3:
        cols += [
            C3[0] * y * (3.0 * xx - yy),
            C3[1] * xy * z,
            C3[2] * y * (4.0 * zz - xx - yy),
            C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
            C3[4] * x * (4.0 * zz - xx - yy),
            C3[5] * z * (xx - yy),
            C3[6] * x * (xx - 3.0 * yy),
        ]
    return torch.stack(cols, -1)


def eval_sh(degree: int, coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Colours (N, 3) of SH coefficients (N, K >= (degree+1)^2, 3) seen along unit
    directions dirs (N, 3) (from the camera centre to the Gaussian), before the +0.5.

    Differentiable in `coeffs` and `dirs`; one broadcast product and sum, so that the
    backward pass is one product too (indexing each coefficient would cost a full-size
    zero tensor per basis in the backward; torch's bmm is slow at this shape on the CPU)."""
    k = num_sh_bases(degree)
    basis = sh_basis(degree, dirs)
    return (basis[:, :, None] * coeffs[:, :k]).sum(1)
