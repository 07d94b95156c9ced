"""A set of 3D Gaussians as plain tensors, its initialisation from SfM points, and the
standard Inria `.ply` layout that splat viewers open.

Stored (optimized) quantities, as in the Inria code: means (N, 3) scene units,
log_scales (N, 3), quats (N, 4) (w, x, y, z, unnormalized), opacity_logits (N,),
sh0 (N, 1, 3) and shN (N, K - 1, 3) spherical-harmonic coefficients.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .sh import num_sh_bases, rgb_to_sh

FIELDS = ("means", "log_scales", "quats", "opacity_logits", "sh0", "shN")


def init_from_points(xyz: np.ndarray, rgb: np.ndarray, sh_degree: int, init_opacity: float = 0.1) -> dict[str, torch.Tensor]:
    """Gaussians at SfM points: xyz (N, 3), rgb (N, 3) uint8. Isotropic scales = the
    root mean squared distance to the 3 nearest neighbours; opacity `init_opacity`."""
    from scipy.spatial import cKDTree

    if len(xyz) < 4:
        raise ValueError(f"need at least 4 SfM points to initialise Gaussians, got {len(xyz)}")
    d, _ = cKDTree(xyz).query(xyz, k=4)
    dist = np.sqrt(np.mean(d[:, 1:] ** 2, axis=1))
    dist = np.maximum(dist, np.percentile(dist, 1) if len(dist) > 100 else 1e-7)
    dist = np.maximum(dist, 1e-7)
    n = len(xyz)
    colors = torch.from_numpy(rgb.astype(np.float32) / 255.0)
    return {
        "means": torch.from_numpy(xyz.astype(np.float32)),
        "log_scales": torch.from_numpy(np.log(dist).astype(np.float32))[:, None].repeat(1, 3),
        "quats": torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(n, 1),
        "opacity_logits": torch.full((n,), float(np.log(init_opacity / (1 - init_opacity)))),
        "sh0": rgb_to_sh(colors)[:, None, :],
        "shN": torch.zeros(n, num_sh_bases(sh_degree) - 1, 3),
    }


def write_ply(path: Path, g: dict[str, torch.Tensor]) -> None:
    """The Inria layout: x y z nx ny nz f_dc_0..2 f_rest_* opacity scale_0..2 rot_0..3,
    float32, binary little-endian. f_rest is channel-major (all of red's coefficients first)."""
    from plyfile import PlyData, PlyElement

    means = g["means"].detach().cpu().numpy()
    n = means.shape[0]
    dc = g["sh0"].detach().cpu().numpy().reshape(n, 3)
    rest = g["shN"].detach().cpu().numpy().transpose(0, 2, 1).reshape(n, -1)
    cols = [("x", means[:, 0]), ("y", means[:, 1]), ("z", means[:, 2])]
    cols += [(f"n{a}", np.zeros(n, np.float32)) for a in "xyz"]
    cols += [(f"f_dc_{i}", dc[:, i]) for i in range(3)]
    cols += [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
    cols += [("opacity", g["opacity_logits"].detach().cpu().numpy())]
    s = g["log_scales"].detach().cpu().numpy()
    cols += [(f"scale_{i}", s[:, i]) for i in range(3)]
    q = g["quats"].detach().cpu().numpy()
    cols += [(f"rot_{i}", q[:, i]) for i in range(4)]
    arr = np.empty(n, dtype=[(name, "<f4") for name, _ in cols])
    for name, v in cols:
        arr[name] = v
    PlyData([PlyElement.describe(arr, "vertex")], byte_order="<").write(str(path))


def read_ply(path: Path) -> tuple[dict[str, torch.Tensor], int]:
    """Gaussians of an Inria-layout .ply and their SH degree."""
    from plyfile import PlyData

    v = PlyData.read(str(path))["vertex"].data
    names = v.dtype.names
    n = len(v)

    def stack(prefix: str, count: int) -> np.ndarray:
        return np.stack([np.asarray(v[f"{prefix}{i}"], np.float32) for i in range(count)], axis=1) if count else np.zeros((n, 0), np.float32)

    n_rest = sum(1 for k in names if k.startswith("f_rest_"))
    degree = {0: 0, 9: 1, 24: 2, 45: 3}.get(n_rest)
    if degree is None:
        raise ValueError(f"{path}: {n_rest} f_rest fields do not match an SH degree 0-3")
    k = num_sh_bases(degree)
    g = {
        "means": torch.from_numpy(np.stack([np.asarray(v[a], np.float32) for a in "xyz"], 1)),
        "log_scales": torch.from_numpy(stack("scale_", 3)),
        "quats": torch.from_numpy(stack("rot_", 4)),
        "opacity_logits": torch.from_numpy(np.asarray(v["opacity"], np.float32).copy()),
        "sh0": torch.from_numpy(stack("f_dc_", 3))[:, None, :],
        "shN": torch.from_numpy(stack("f_rest_", n_rest).reshape(n, 3, k - 1).transpose(0, 2, 1).copy()),
    }
    return g, degree
