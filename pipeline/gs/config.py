"""Training configuration and backend names, free of torch and numba so that the stage
registry (imported by every `ibr` command) stays light."""

from __future__ import annotations

from dataclasses import dataclass

BACKENDS = ("auto", "cpu", "gsplat")


@dataclass(frozen=True)
class TrainConfig:
    """Training schedule. The defaults are a 3000-iteration version of the Inria schedule
    (30k iterations, densification 500..15k, reset every 3k); learning rates are Inria's
    (means: times the scene extent, decaying to lr_means_final). Iteration counts are
    steps of one training view each. densify_grad_threshold: mean NDC-space gradient of
    the 2D mean. percent_dense: clone/split boundary as a share of the extent.
    opacity_reset_every: 0 = never (and then no pruning of large Gaussians either).
    coarse_levels: train the first `coarse_until` share of the iterations at 1/2**level
    resolution, halving the level step by step. backend: auto, cpu or gsplat."""

    iterations: int = 3000
    sh_degree: int = 3
    sh_increase_every: int = 500
    max_gaussians: int = 200_000
    densify_from: int = 300
    densify_until: int = 2400
    densify_every: int = 100
    densify_grad_threshold: float = 0.0002
    opacity_reset_every: int = 1500
    percent_dense: float = 0.01
    prune_opacity: float = 0.005
    lambda_dssim: float = 0.2
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    lr_opacities: float = 5e-2
    lr_sh0: float = 2.5e-3
    lr_shN: float = 2.5e-3 / 20
    coarse_levels: int = 1
    coarse_until: float = 0.3
    seed: int = 0
    backend: str = "auto"
