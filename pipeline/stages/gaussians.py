"""gaussians: 3D Gaussian Splatting (Kerbl et al. 2023) trained on the training views.

Initialised from the SfM points, trained with pipeline.gs.train (CPU kernels, or gsplat
where CUDA is present), written as the standard Inria `point_cloud.ply` (exported to
`out/gaussians.ply`) with `gaussians.json` (count, SH degree, training statistics).

Checkpoints: every CHECKPOINT_SECONDS of training the full trainer state (parameters,
Adam moments, densification statistics, random state) is saved as `.npz` in the stage's
resume folder (`<workdir>/cache/gaussians/.resume-<key>/`); a run of the same key that
finds one resumes from it. The folder is deleted when the artifact is published.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from ..colmap_io import model_points, read_model
from ..dag import Stage, StageContext
from ..errors import InputError
from ..gs.config import BACKENDS, TrainConfig
from ..render import BACKGROUND
from .split import training_views

CHECKPOINT_SECONDS = float(os.environ.get("IBR_CHECKPOINT_SECONDS", "30"))
CHECKPOINT = "checkpoint.npz"


@dataclass(frozen=True)
class GaussiansParams(TrainConfig):
    """Training parameters (pipeline.gs.train.TrainConfig) and:
    resolution: training image size as a fraction of the undistorted photos;
    max_size: and at most this many pixels on the longest side (0 = no limit), as the
    Inria code, which trains on images of at most 1600 px."""

    resolution: float = 1.0
    max_size: int = 1600

    def __post_init__(self):
        if self.iterations < 1:
            raise ValueError("gaussians.iterations must be >= 1")
        if not 0 <= self.sh_degree <= 3:
            raise ValueError("gaussians.sh_degree must be 0..3")
        if not 0 < self.resolution <= 1:
            raise ValueError("gaussians.resolution must be in (0, 1]")
        if self.max_size < 0:
            raise ValueError("gaussians.max_size must be >= 0 (0 = no limit)")
        if self.max_gaussians < 1:
            raise ValueError("gaussians.max_gaussians must be >= 1")
        if self.backend not in BACKENDS:
            raise ValueError(f"gaussians.backend must be one of {', '.join(BACKENDS)}")
        if not 0 <= self.coarse_levels <= 4 or not 0 < self.coarse_until <= 1:
            raise ValueError("gaussians.coarse_levels must be 0..4 and coarse_until in (0, 1]")


def train_config(p: GaussiansParams) -> TrainConfig:
    names = {f.name for f in fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in asdict(p).items() if k in names})


def training_scale(width: int, height: int, resolution: float, max_size: int) -> float:
    """Scale factor of the training images: `resolution`, lowered so that the longest
    side is at most `max_size` (0 = no limit)."""
    s = resolution
    if max_size > 0:
        s = min(s, max_size / max(width, height))
    return s


def _training_views(sfm, split, resolution: float, max_size: int = 0):
    cams, images = [], []
    for cam, img in training_views(sfm, split):
        scale = training_scale(cam.width, cam.height, resolution, max_size)
        if scale < 1:
            import cv2

            w, h = max(1, round(cam.width * scale)), max(1, round(cam.height * scale))
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            cam = cam.scaled(w, h)
        cams.append(cam)
        images.append(img)
    return cams, images


def save_checkpoint(path: Path, state: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".part.npz")
    np.savez(tmp, **state)
    os.replace(tmp, path)


def run(ctx: StageContext) -> dict:
    from ..gs.model import init_from_points, write_ply
    from ..gs.rasterize import resolve_backend
    from ..gs.train import Trainer

    p: GaussiansParams = ctx.params
    sfm, split = ctx.inputs["sfm"], ctx.inputs["split"]
    rec = read_model(sfm.file("sparse/0"))
    xyz, rgb, _ = model_points(rec)
    if len(xyz) < 4:
        raise InputError(f"gaussians: the SfM model has {len(xyz)} points; at least 4 are needed to initialise Gaussians")
    cams, images = _training_views(sfm, split, p.resolution, p.max_size)
    if not cams:
        raise InputError("gaussians: no training views (every view is held out)")
    radius = json.loads(sfm.file("scene.json").read_text())["radius"]
    extent = 1.1 * radius  # Inria: 1.1 x the cameras' distance from their centre
    try:
        backend = resolve_backend(p.backend)
    except RuntimeError as e:
        raise InputError(f"gaussians.backend={p.backend}: {e}; use backend=cpu or auto") from None

    def new_trainer():
        return Trainer(train_config(p), init_from_points(xyz, rgb, p.sh_degree), cams, images, extent, BACKGROUND)

    trainer = new_trainer()
    ckpt = ctx.scratch / CHECKPOINT if ctx.scratch else None
    resumed_from = 0
    if ckpt is not None and ckpt.is_file():
        try:
            with np.load(ckpt) as z:
                trainer.load_state({k: z[k] for k in z.files})
            resumed_from = trainer.step
            ctx.info(f"resumed training from the checkpoint at iteration {resumed_from}")
        except (OSError, ValueError, KeyError) as e:
            ctx.warn(f"ignoring an unreadable checkpoint ({e}); training from the start")
            trainer = new_trainer()

    task = ctx.progress.task(f"training ({backend})", p.iterations)
    task.advance(trainer.step)
    t0 = time.perf_counter()
    last_ckpt = t0
    losses = []
    while trainer.step < p.iterations:
        losses.append(trainer.train_step())
        task.advance(1, f"training ({backend}) {trainer.count:,} Gaussians, loss {np.mean(losses[-50:]):.4f}")
        if ckpt is not None and time.perf_counter() - last_ckpt > CHECKPOINT_SECONDS and trainer.step < p.iterations:
            save_checkpoint(ckpt, trainer.state())
            last_ckpt = time.perf_counter()
    task.done()
    seconds = time.perf_counter() - t0
    write_ply(ctx.out / "point_cloud.ply", trainer.gaussians())
    steps = max(1, trainer.step - resumed_from)
    report = {
        "count": trainer.count,
        "sh_degree": p.sh_degree,
        "iterations": p.iterations,
        "resumed_from": resumed_from,
        "backend": backend,
        "train_seconds": round(seconds, 2),
        "seconds_per_iteration": round(seconds / steps, 4),
        "timings_s": {k: round(v, 2) for k, v in trainer.timings.items()},
        "final_loss": float(np.mean(losses[-50:])) if losses else None,
        "training_views": len(cams),
        "training_size": [cams[0].width, cams[0].height],
    }
    (ctx.out / "gaussians.json").write_text(json.dumps(report, indent=1))
    ctx.info(f"{trainer.count:,} Gaussians after {p.iterations} iterations, {seconds:.0f} s ({report['seconds_per_iteration']:.3f} s/iteration)")
    return {"count": trainer.count, "train_seconds": report["train_seconds"], "resumed_from": resumed_from}


STAGE = Stage(
    name="gaussians",
    version="1",
    params=GaussiansParams,
    needs=("sfm", "split"),
    run=run,
    summary="train 3D Gaussians on the training views (CPU kernels or gsplat); Inria .ply",
    exports=(("point_cloud.ply", "gaussians.ply"),),
)
