"""Plane-sweep multi-view stereo on the CPU (torch), with geometric-consistency filtering.

For a reference view: fronto-parallel planes at `num_depths` depths uniform in inverse
depth over the range of the SfM points it sees; each source image is warped onto every
plane (a homography, torch grid_sample), compared with the reference by zero-mean NCC in
a square window (box filters), and the per-source costs 1 - NCC are aggregated as the mean
of the best half (robust to occlusion). The winner is refined to sub-hypothesis precision
by a parabola through its neighbours in inverse depth. Pixels with weak texture (window
standard deviation below `min_texture_std`) or a poor match (NCC below `min_ncc`) get no
depth. `geometric_filter` then keeps only depths that `min_consistent` other views agree
with (reprojection error in pixels and relative depth error).

Shapes: images (H, W) float32 gray in [0, 1]; depth (H, W) float32 z-depth, 0 = none.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ...geometry.camera import Camera


@dataclass(frozen=True)
class SweepOptions:
    num_depths: int = 160
    window: int = 7
    min_ncc: float = 0.5
    min_texture_std: float = 0.015
    batch: int = 16  # hypotheses per torch call (bounds memory)


def _box(x: torch.Tensor, k: int) -> torch.Tensor:
    """Mean over a k x k window (clipped at the borders), as two 1-D passes."""
    x = F.avg_pool2d(x, (1, k), stride=1, padding=(0, k // 2), count_include_pad=False)
    return F.avg_pool2d(x, (k, 1), stride=1, padding=(k // 2, 0), count_include_pad=False)


def _homography_grid(ref: Camera, src: Camera, depths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """grid_sample coordinates (D, H, W, 2) in src of ref's pixels on the planes z = d, and
    (D, 1, H, W) bool: the point is in front of src and inside its image."""
    H, W = ref.height, ref.width
    R = src.R @ ref.R.T
    t = src.t - R @ ref.t
    Kr_inv = np.linalg.inv(ref.K)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32) + 0.5, torch.arange(W, dtype=torch.float32) + 0.5, indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(-1, 3)  # (HW, 3)
    base = pix @ torch.from_numpy((src.K @ R @ Kr_inv).T.astype(np.float32))  # (HW, 3)
    b = torch.from_numpy((src.K @ t).astype(np.float32))
    # x_src ~ K_s (R d ray + t) = d * base + b
    p = depths.float()[:, None, None] * base[None] + b[None, None]
    z = p[..., 2]
    zs = z.clamp(min=1e-6)
    # align_corners=False: -1 is the left edge of pixel 0, pixel centres at +0.5
    gx = p[..., 0] / zs * (2.0 / src.width) - 1
    gy = p[..., 1] / zs * (2.0 / src.height) - 1
    valid = (z > 1e-6) & (gx.abs() <= 1) & (gy.abs() <= 1)
    grid = torch.stack([gx, gy], dim=-1).reshape(len(depths), H, W, 2)
    return grid, valid.reshape(len(depths), 1, H, W)


def plane_sweep(
    ref: Camera,
    ref_img: np.ndarray,
    sources: list[tuple[Camera, np.ndarray]],
    depth_range: tuple[float, float],
    opt: SweepOptions,
    progress=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) and NCC score (H, W) of `ref`; depth 0 where filtered out."""
    H, W = ref_img.shape
    k = opt.window
    r = torch.from_numpy(ref_img)[None, None]
    mu_r = _box(r, k)
    var_r = (_box(r * r, k) - mu_r**2).clamp(min=0)
    std_r = var_r.sqrt()
    inv = torch.linspace(1.0 / depth_range[0], 1.0 / depth_range[1], opt.num_depths, dtype=torch.float64)
    depths = 1.0 / inv
    n_best = max(1, (len(sources) + 1) // 2)
    cost = torch.empty(opt.num_depths, H, W)
    srcs = [(cam, torch.from_numpy(img)[None, None]) for cam, img in sources]
    for start in range(0, opt.num_depths, opt.batch):
        d = depths[start : start + opt.batch]
        per_src = []
        for cam, img in srcs:
            grid, valid = _homography_grid(ref, cam, d)
            warped = F.grid_sample(img.expand(len(d), 1, *img.shape[2:]), grid, mode="bilinear", padding_mode="border", align_corners=False)
            mu_w = _box(warped, k)
            var_w = (_box(warped * warped, k) - mu_w**2).clamp(min=0)
            cov = _box(warped * r, k) - mu_w * mu_r
            ncc = cov / (var_w.sqrt() * std_r + 1e-6)
            c = (1.0 - ncc).clamp(0, 2)
            c = torch.where(valid, c, torch.full_like(c, 2.0))
            per_src.append(c[:, 0])
        stack = torch.stack(per_src, dim=0)  # (S, D_b, H, W)
        best = torch.topk(stack, n_best, dim=0, largest=False).values.mean(dim=0)
        cost[start : start + len(d)] = best
        if progress is not None:
            progress(len(d))
    idx = cost.argmin(dim=0)  # (H, W)
    c0 = cost.gather(0, idx[None])[0]
    lo = cost.gather(0, (idx - 1).clamp(min=0)[None])[0]
    hi = cost.gather(0, (idx + 1).clamp(max=opt.num_depths - 1)[None])[0]
    denom = lo - 2 * c0 + hi
    offset = torch.where((denom > 1e-9) & (idx > 0) & (idx < opt.num_depths - 1), 0.5 * (lo - hi) / denom, torch.zeros_like(c0))
    offset = offset.clamp(-0.5, 0.5)
    step = (inv[1] - inv[0]).float() if opt.num_depths > 1 else torch.tensor(0.0)
    inv_best = inv.float()[idx] + offset * step
    depth = 1.0 / inv_best
    ncc_best = 1.0 - c0
    keep = (ncc_best >= opt.min_ncc) & (std_r[0, 0] >= opt.min_texture_std) & (idx > 0) & (idx < opt.num_depths - 1)
    depth = torch.where(keep, depth, torch.zeros_like(depth))
    return depth.numpy().astype(np.float32), ncc_best.numpy().astype(np.float32)


def geometric_filter(
    cams: dict[str, Camera],
    depths: dict[str, np.ndarray],
    neighbours: dict[str, list[str]],
    max_reproj_px: float = 1.0,
    max_rel_depth: float = 0.01,
    min_consistent: int = 2,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Keep a depth where >= min_consistent neighbouring views agree (forward-backward check).

    Returns filtered depths and per-pixel counts of consistent views (H, W) uint8.
    """
    out, counts = {}, {}
    for name, d in depths.items():
        ref = cams[name]
        H, W = d.shape
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        uv = np.stack([u.ravel() + 0.5, v.ravel() + 0.5], 1)
        dd = d.ravel().astype(np.float64)
        has = dd > 0
        pts = ref.unproject(uv[has], dd[has])
        count = np.zeros(H * W, np.int32)
        for other in neighbours.get(name, []):
            if other not in depths:
                continue
            src = cams[other]
            ds = depths[other]
            uv_s, z_s = src.project(pts)
            ok = z_s > 0
            ix = np.floor(uv_s[:, 0]).astype(int)
            iy = np.floor(uv_s[:, 1]).astype(int)
            ok &= (ix >= 0) & (ix < src.width) & (iy >= 0) & (iy < src.height)
            back = np.zeros(len(pts))
            back[ok] = ds[iy[ok], ix[ok]]
            ok &= back > 0
            q = src.unproject(np.stack([ix[ok] + 0.5, iy[ok] + 0.5], 1), back[ok])
            uv_r, z_r = ref.project(q)
            err = np.linalg.norm(uv_r - uv[has][ok], axis=1)
            rel = np.abs(z_r - dd[has][ok]) / dd[has][ok]
            good = np.zeros(len(pts), bool)
            good[np.flatnonzero(ok)[(err < max_reproj_px) & (rel < max_rel_depth)]] = True
            idx = np.flatnonzero(has)
            count[idx[good]] += 1
        need = min(min_consistent, max(1, len([o for o in neighbours.get(name, []) if o in depths])))
        keep = count >= need
        out[name] = np.where(keep.reshape(H, W), d, 0.0).astype(np.float32)
        counts[name] = np.minimum(count, 255).reshape(H, W).astype(np.uint8)
    return out, counts


def normals_from_depth(cam: Camera, depth: np.ndarray) -> np.ndarray:
    """(H, W, 3) unit normals in camera coordinates, facing the camera (z < 0); 0 where unknown."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    Kinv = np.linalg.inv(cam.K)
    rays = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1) @ Kinv.T
    P = rays * depth[..., None]
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(norm > 1e-12, n / np.maximum(norm, 1e-12), 0.0)
    flip = n[..., 2] > 0
    n[flip] *= -1
    valid = depth > 0
    valid[:, 1:-1] &= (depth[:, 2:] > 0) & (depth[:, :-2] > 0)
    valid[1:-1] &= (depth[2:] > 0) & (depth[:-2] > 0)
    valid[[0, -1]] = False
    valid[:, [0, -1]] = False
    n[~valid] = 0
    return n.astype(np.float32)
