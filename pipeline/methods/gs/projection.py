"""Projection of 3D Gaussians to screen-space 2D Gaussians (EWA splatting), in torch.

The definition, differentiated by autograd: the reference for the C++ projection with its
hand-written backward (pipeline/methods/gs/kernels/projection.cpp), which training uses where
it is built (pipeline.methods.gs.rasterize.project).
Conventions: OpenCV camera axes, world-to-camera viewmat (4, 4) (x_cam = R x + t), K (3, 3)
in pixels with pixel centres at +0.5, quaternions (w, x, y, z), scales in scene units.
"""

from __future__ import annotations

import torch

DILATION = 0.3  # px^2 added to the 2D covariance's diagonal (low-pass filter, as Inria)


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """(N, 4) quaternions (w, x, y, z), any norm -> (N, 3, 3) rotation matrices."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(-1, 3, 3)


def covariances(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """(N, 3, 3) world covariances R S S^T R^T from quats (N, 4) and scales (N, 3)."""
    M = quat_to_rotmat(quats) * scales[:, None, :]
    return M @ M.transpose(1, 2)


def project_gaussians(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    near: float = 0.01,
    opacities: torch.Tensor | None = None,
):
    """EWA projection.

    means (N, 3), quats (N, 4), scales (N, 3), viewmat (4, 4), K (3, 3).
    Returns means2d (N, 2) px, conics (N, 3) = (a, b, c) of the inverse 2D covariance,
    depths (N,) camera z, extents (N, 2) int64 half-size in px of the bounding box (0 where
    culled: behind `near`, degenerate, off screen or below alpha 1/255 everywhere).
    The box is 3 sigma per axis, or less where `opacities` (N,) make alpha < 1/255
    (opacity * exp(-r^2 / 2) < 1/255) inside 3 sigma.
    """
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    pc = means @ R.T + t
    x, y, z = pc.unbind(-1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    valid = z > near
    zs = torch.where(valid, z, torch.ones_like(z))
    # Clamp the Jacobian's point to the field of view plus 30 % of the image (as gsplat),
    # so that Gaussians far off screen do not get huge footprints.
    tx = (x / zs).clamp(-(cx / fx + 0.3 * width / fx), (width - cx) / fx + 0.3 * width / fx) * zs
    ty = (y / zs).clamp(-(cy / fy + 0.3 * height / fy), (height - cy) / fy + 0.3 * height / fy) * zs
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * tx / (zs * zs), zero, fy / zs, -fy * ty / (zs * zs)], -1).reshape(-1, 2, 3)
    cov_c = R @ covariances(quats, scales) @ R.T
    cov2d = J @ cov_c @ J.transpose(1, 2)
    a = cov2d[:, 0, 0] + DILATION
    b = cov2d[:, 0, 1]
    c = cov2d[:, 1, 1] + DILATION
    det = a * c - b * b
    valid = valid & (det > 0)
    det_s = torch.where(valid, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], -1)
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], -1)
    with torch.no_grad():
        k = torch.full_like(a, 3.0)
        if opacities is not None:
            k = torch.minimum(k, torch.sqrt(2.0 * torch.log((255.0 * opacities.detach()).clamp_min(1.0))))
        ext = (k[:, None] * torch.stack([a.clamp_min(0).sqrt(), c.clamp_min(0).sqrt()], -1)).ceil()
        on_screen = (
            (means2d[:, 0] + ext[:, 0] > 0)
            & (means2d[:, 0] - ext[:, 0] < width)
            & (means2d[:, 1] + ext[:, 1] > 0)
            & (means2d[:, 1] - ext[:, 1] < height)
        )
        keep = valid & on_screen & torch.isfinite(ext).all(-1) & (k > 0)
        extents = torch.where(keep[:, None], ext, torch.zeros_like(ext)).to(torch.int64)
    return means2d, conics, z, extents

