"""Training 3D Gaussians against photos (Kerbl et al. 2023), on the CPU kernels or gsplat.

`Trainer` holds the Gaussians, an Adam optimizer written out here (so that densification
can grow and shrink its moments with the parameters), the densification statistics and
the random state; `state()` / `load_state()` round-trip all of it through plain arrays
for checkpoints. Schedules follow the Inria code: position learning rate scaled by the
scene extent with exponential decay, one more SH degree every `sh_increase_every`
iterations, densification by the mean screen-space (NDC) positional gradient between
`densify_from` and `densify_until` (clone small Gaussians, split large ones into two
with scales / 1.6), pruning of transparent and oversized ones, and an opacity reset.
"""

from __future__ import annotations

import math
import time
import numpy as np
import torch

from .config import TrainConfig
from ...render.losses import training_loss
from .model import FIELDS
from .projection import quat_to_rotmat
from .rasterize import rasterization, resolve_backend


class Adam:
    """Adam over a dict of tensors (betas 0.9, 0.999, eps 1e-15 as the 3DGS code)."""

    def __init__(self, params: dict[str, torch.Tensor], lrs: dict[str, float], eps: float = 1e-15):
        self.lrs = dict(lrs)
        self.eps = eps
        self.b1, self.b2 = 0.9, 0.999
        self.m = {k: torch.zeros_like(v) for k, v in params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in params.items()}
        self.t = 0

    @torch.no_grad()
    def step(self, params: dict[str, torch.Tensor]) -> None:
        self.t += 1
        bc1 = 1 - self.b1**self.t
        bc2 = 1 - self.b2**self.t
        for k, p in params.items():
            if p.grad is None:
                continue
            g = p.grad
            m, v = self.m[k], self.v[k]
            m.mul_(self.b1).add_(g, alpha=1 - self.b1)
            v.mul_(self.b2).addcmul_(g, g, value=1 - self.b2)
            denom = (v / bc2).sqrt_().add_(self.eps)
            p.addcdiv_(m, denom, value=-self.lrs[k] / bc1)


class Trainer:
    """Gaussians, optimizer and schedules of one training run.

    cameras: list of pipeline.geometry.camera.Camera; images: list of (H, W, 3) float32 arrays in
    [0, 1] of the same size as their cameras. extent: scene extent in scene units (scales
    the position learning rate and the split/prune sizes). background: (3,) RGB, or None
    for a random colour each step (drawn from the trainer's generator, so a resumed run
    draws the same ones): the Gaussians then cannot leave the background to it.
    masks: None, or per image (H, W) float32 opacity in [0, 1] of photos stored composited
    over `photo_background` (3,) RGB; each step's target is then the photo over the
    step's background instead.
    """

    def __init__(
        self, config: TrainConfig, gaussians: dict[str, torch.Tensor], cameras, images, extent: float, background,
        masks=None, photo_background=(1.0, 1.0, 1.0),
    ):
        import cv2

        self.cfg = config
        # gsplat runs on the GPU: every tensor of training lives there; the CPU kernels
        # take CPU tensors. The random generator stays on the CPU either way.
        self.device = torch.device("cuda") if resolve_backend(config.backend) == "gsplat" else torch.device("cpu")
        dev = self.device
        self.extent = float(extent)
        self.random_background = background is None
        self.background = torch.full((3,), 0.5, device=dev) if background is None else torch.as_tensor(np.asarray(background, np.float32)).to(dev)
        self.near = 0.02 * self.extent
        self.params = {k: gaussians[k].clone().float().to(dev).requires_grad_(True) for k in FIELDS}
        self.opt = Adam(self.params, self._lrs(0))
        self.cameras = cameras
        self.photo_background = torch.as_tensor(np.asarray(photo_background, np.float32)).to(dev)
        self.pyramids = []  # per view, per level: (image tensor, K tensor, width, height)
        self.clear = []  # per view, per level: (H, W, 1) transparency 1 - mask, or None
        for i, (cam, img) in enumerate(zip(cameras, images)):
            levels, clear = [], []
            for level in range(config.coarse_levels + 1):
                if level == 0:
                    w, h, im = cam.width, cam.height, img
                else:
                    w, h = max(1, round(cam.width / 2**level)), max(1, round(cam.height / 2**level))
                    im = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
                K = cam.scaled(w, h).K  # pixel centres at +0.5 scale exactly
                levels.append((torch.from_numpy(np.ascontiguousarray(im, np.float32)).to(dev), torch.from_numpy(K.astype(np.float32)).to(dev), w, h))
                if masks is not None:
                    m = masks[i] if level == 0 else cv2.resize(masks[i], (w, h), interpolation=cv2.INTER_AREA)
                    clear.append(torch.from_numpy(np.ascontiguousarray(1.0 - m, np.float32)[..., None]).to(dev))
            self.pyramids.append(levels)
            self.clear.append(clear or None)
        self.viewmats = [torch.from_numpy(cam.world_to_camera.astype(np.float32)).to(dev) for cam in cameras]
        self.generator = torch.Generator().manual_seed(config.seed)
        self.order: list[int] = []
        self.step = 0
        self._reset_stats()
        self.timings = {"render": 0.0, "loss": 0.0, "backward": 0.0, "optimizer": 0.0, "densify": 0.0}

    # -- schedules ---------------------------------------------------------------

    def _lrs(self, step: int) -> dict[str, float]:
        c = self.cfg
        frac = min(1.0, step / max(1, c.iterations))
        lr_means = math.exp((1 - frac) * math.log(c.lr_means) + frac * math.log(c.lr_means_final)) * self.extent
        return {
            "means": lr_means,
            "log_scales": c.lr_scales,
            "quats": c.lr_quats,
            "opacity_logits": c.lr_opacities,
            "sh0": c.lr_sh0,
            "shN": c.lr_shN,
        }

    def sh_degree(self, step: int) -> int:
        return min(self.cfg.sh_degree, step // max(1, self.cfg.sh_increase_every))

    def level(self, step: int) -> int:
        c = self.cfg
        if c.coarse_levels <= 0:
            return 0
        until = c.coarse_until * c.iterations
        if step >= until:
            return 0
        return c.coarse_levels - int(step / (until / c.coarse_levels))

    @property
    def count(self) -> int:
        return int(self.params["means"].shape[0])

    # -- one iteration -------------------------------------------------------------

    def _next_view(self) -> int:
        if not self.order:
            self.order = torch.randperm(len(self.cameras), generator=self.generator).tolist()
        return self.order.pop()

    def render(self, index: int, level: int = 0, sh_degree: int | None = None):
        img, K, w, h = self.pyramids[index][level]
        p = self.params
        return rasterization(
            p["means"], p["quats"], torch.exp(p["log_scales"]), torch.sigmoid(p["opacity_logits"]),
            torch.cat([p["sh0"], p["shN"]], 1), self.viewmats[index], K, w, h,
            sh_degree=self.sh_degree(self.step) if sh_degree is None else sh_degree,
            background=self.background, near=self.near, backend=self.cfg.backend,
        )

    def target(self, index: int, level: int) -> torch.Tensor:
        """(H, W, 3) the training photo at a pyramid level; a photo with a mask is put over
        the current background instead of the one it was stored over."""
        image = self.pyramids[index][level][0]
        if self.clear[index] is None:
            return image
        return image + self.clear[index][level] * (self.background - self.photo_background)

    def train_step(self) -> float:
        """One iteration; returns the loss."""
        c = self.cfg
        index = self._next_view()
        if self.random_background:
            self.background = torch.rand(3, generator=self.generator).to(self.device)
        level = self.level(self.step)
        target = self.target(index, level)
        _, _, w, h = self.pyramids[index][level]
        t0 = time.perf_counter()
        image, _, info = self.render(index, level)
        info["means2d"].retain_grad()
        t1 = time.perf_counter()
        loss = training_loss(image, target, c.lambda_dssim)
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        self._accumulate(info, w, h)
        for k, lr in self._lrs(self.step).items():
            self.opt.lrs[k] = lr
        self.opt.step(self.params)
        for p in self.params.values():
            p.grad = None
        t4 = time.perf_counter()
        self.step += 1
        s = self.step
        if s < c.densify_until:
            if s > c.densify_from and s % c.densify_every == 0:
                self.densify_and_prune(prune_large=0 < c.opacity_reset_every < s)
            if c.opacity_reset_every > 0 and s % c.opacity_reset_every == 0:
                self.reset_opacity()
        t5 = time.perf_counter()
        for name, dt in zip(self.timings, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
            self.timings[name] += dt
        return float(loss.detach())

    # -- densification -------------------------------------------------------------

    def _reset_stats(self) -> None:
        n = self.count
        self.grad_accum = torch.zeros(n, device=self.device)
        self.grad_count = torch.zeros(n, device=self.device)
        self.max_radius = torch.zeros(n, device=self.device)

    @torch.no_grad()
    def _accumulate(self, info, width: int, height: int) -> None:
        g = info["means2d"].grad
        if g is None:
            return
        g = g.reshape(-1, 2)
        ext = info["extents"].reshape(-1, 2)
        visible = ext[:, 0] > 0
        ndc = torch.stack([g[:, 0] * width / 2, g[:, 1] * height / 2], -1).norm(dim=-1)
        self.grad_accum[visible] += ndc[visible]
        self.grad_count[visible] += 1
        radius = ext.max(dim=-1).values.float() / max(width, height)
        self.max_radius = torch.maximum(self.max_radius, torch.where(visible, radius, torch.zeros_like(radius)))

    @torch.no_grad()
    def densify_and_prune(self, prune_large: bool) -> dict:
        c = self.cfg
        p = self.params
        mean_grad = self.grad_accum / self.grad_count.clamp_min(1)
        big_grad = mean_grad >= c.densify_grad_threshold
        max_scale = torch.exp(p["log_scales"]).max(dim=-1).values
        small = max_scale <= c.percent_dense * self.extent
        clone = big_grad & small
        split = big_grad & ~small
        room = c.max_gaussians - self.count
        n_new = int(clone.sum()) + int(split.sum())
        if n_new > room:  # keep the candidates with the largest gradients
            cand = (clone | split).nonzero().squeeze(1)
            keep = cand[torch.argsort(mean_grad[cand], descending=True)[: max(0, room)]]
            sel = torch.zeros_like(clone)
            sel[keep] = True
            clone &= sel
            split &= sel
        # Split: two samples from each large Gaussian, scales / 1.6; the original goes.
        si = split.nonzero().squeeze(1)
        scales = torch.exp(p["log_scales"][si])
        R = quat_to_rotmat(p["quats"][si])
        noise = torch.randn(2, len(si), 3, generator=self.generator).to(self.device)
        offsets = (R @ (noise * scales)[..., None]).squeeze(-1)
        new = {}
        for k in FIELDS:
            src = p[k].detach()
            parts = [src, src[clone], src[si].repeat(2, *([1] * (src.dim() - 1)))]
            new[k] = torch.cat(parts)
        n0, nc = self.count, int(clone.sum())
        split_rows = slice(n0 + nc, n0 + nc + 2 * len(si))
        new["means"][split_rows] = (p["means"][si][None] + offsets).reshape(-1, 3)
        new["log_scales"][split_rows] = torch.log(scales / 1.6).repeat(2, 1)
        keep = torch.ones(new["means"].shape[0], dtype=torch.bool, device=self.device)
        keep[si] = False
        # Prune transparent Gaussians and, after the first opacity reset, oversized ones.
        opac = torch.sigmoid(new["opacity_logits"])
        keep &= opac >= c.prune_opacity
        if prune_large:
            radius = torch.cat([self.max_radius, self.max_radius[clone], self.max_radius.new_zeros(2 * len(si))])
            world = torch.exp(new["log_scales"]).max(dim=-1).values
            keep &= ~((radius > 0.15) | (world > 0.1 * self.extent))  # radius: share of the image, as gsplat's prune_scale2d
        self._replace(new, keep, clone, si)
        return {"cloned": nc, "split": len(si), "count": self.count}

    def _replace(self, new: dict[str, torch.Tensor], keep: torch.Tensor, clone: torch.Tensor, split_idx: torch.Tensor) -> None:
        """Install the grown parameters, extend the Adam moments with zeros, apply `keep`."""
        for k in FIELDS:
            extra = new[k].shape[0] - self.params[k].shape[0]
            for moments in (self.opt.m, self.opt.v):
                old = moments[k]
                moments[k] = torch.cat([old, old.new_zeros((extra, *old.shape[1:]))])[keep].contiguous()
            self.params[k] = new[k][keep].contiguous().requires_grad_(True)
        self._reset_stats()

    @torch.no_grad()
    def reset_opacity(self) -> None:
        """Cap every opacity at 0.01 and clear its Adam moments (Inria's reset_opacity)."""
        cap = math.log(0.01 / 0.99)
        self.params["opacity_logits"].clamp_(max=cap)
        self.opt.m["opacity_logits"].zero_()
        self.opt.v["opacity_logits"].zero_()

    # -- checkpoints -----------------------------------------------------------------

    def state(self) -> dict[str, np.ndarray]:
        out = {}
        for k in FIELDS:
            out[f"param/{k}"] = self.params[k].detach().cpu().numpy()
            out[f"adam_m/{k}"] = self.opt.m[k].cpu().numpy()
            out[f"adam_v/{k}"] = self.opt.v[k].cpu().numpy()
        out["adam_t"] = np.array(self.opt.t)
        out["step"] = np.array(self.step)
        out["order"] = np.array(self.order, np.int64)
        out["rng"] = self.generator.get_state().numpy()
        out["grad_accum"] = self.grad_accum.cpu().numpy()
        out["grad_count"] = self.grad_count.cpu().numpy()
        out["max_radius"] = self.max_radius.cpu().numpy()
        return out

    def load_state(self, s: dict[str, np.ndarray]) -> None:
        for k in FIELDS:
            self.params[k] = torch.from_numpy(np.array(s[f"param/{k}"])).to(self.device).requires_grad_(True)
            self.opt.m[k] = torch.from_numpy(np.array(s[f"adam_m/{k}"])).to(self.device)
            self.opt.v[k] = torch.from_numpy(np.array(s[f"adam_v/{k}"])).to(self.device)
        self.opt.t = int(s["adam_t"])
        self.step = int(s["step"])
        self.order = [int(i) for i in s["order"]]
        self.generator.set_state(torch.from_numpy(np.array(s["rng"], np.uint8)))
        self.grad_accum = torch.from_numpy(np.array(s["grad_accum"])).to(self.device)
        self.grad_count = torch.from_numpy(np.array(s["grad_count"])).to(self.device)
        self.max_radius = torch.from_numpy(np.array(s["max_radius"])).to(self.device)

    def gaussians(self) -> dict[str, torch.Tensor]:
        return {k: v.detach().cpu() for k, v in self.params.items()}
