"""Training configuration and backend names, free of torch and numba so that the method
registry (imported by every `ibr` command) stays light.

The defaults are a 3000-iteration version of the Inria schedule (30k iterations,
densification 500..15k, opacity reset every 3k); the learning rates are Inria's (means:
times the scene extent, decaying to lr_means_final). An iteration is a step on one
training view.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ...core.params import Params, param

BACKENDS = ("auto", "cpu", "gsplat")
Backend = Literal["auto", "cpu", "gsplat"]


@dataclass(frozen=True)
class TrainConfig(Params):
    iterations: int = param(3000, "training steps, one training view each", ge=1)
    sh_degree: int = param(3, "spherical-harmonics degree of the colours", ge=0, le=3)
    sh_increase_every: int = param(500, "one more SH band every this many steps", ge=1)
    max_gaussians: int = param(200_000, "densification stops growing past this count", ge=1)
    densify_from: int = param(300, "clone / split by screen-space gradient from this step", ge=0)
    densify_until: int = param(2400, "until this step", ge=0)
    densify_every: int = param(100, "every this many steps", ge=1)
    densify_grad_threshold: float = param(0.0002, "mean NDC-space gradient of a 2D mean that densifies it", gt=0)
    opacity_reset_every: int = param(1500, "reset opacities every this many steps; 0 = never (and no pruning of large Gaussians)", ge=0)
    percent_dense: float = param(0.01, "clone below, split above this share of the scene extent", gt=0)
    prune_opacity: float = param(0.005, "Gaussians less opaque than this are pruned", ge=0, lt=1)
    lambda_dssim: float = param(0.2, "loss = (1 - l) L1 + l (1 - SSIM)", ge=0, le=1)
    lr_means: float = param(1.6e-4, "learning rate of the means, times the scene extent", ge=0)
    lr_means_final: float = param(1.6e-6, "exponential decay of lr_means to this at the last step", ge=0)
    lr_scales: float = param(5e-3, "learning rate of the log scales", ge=0)
    lr_quats: float = param(1e-3, "learning rate of the rotations", ge=0)
    lr_opacities: float = param(5e-2, "learning rate of the opacity logits", ge=0)
    lr_sh0: float = param(2.5e-3, "learning rate of the SH band 0 (base colour)", ge=0)
    lr_shN: float = param(2.5e-3 / 20, "learning rate of the higher SH bands", ge=0)
    coarse_levels: int = param(1, "train the first coarse_until of the steps at 1/2**level resolution, halving step by step", ge=0, le=4)
    coarse_until: float = param(0.3, "share of the steps trained coarse", gt=0, le=1)
    seed: int = param(0, "random seed of the view order and densification")
    backend: Backend = param("auto", "cpu (this project's kernels), gsplat (CUDA), auto: gsplat where CUDA and gsplat are present")
