"""gaussians: 3D Gaussian Splatting (Kerbl et al. 2023) trained on the training views.

Initialised from the SfM points, trained with train.py (CPU kernels, or gsplat
where CUDA is present), written as the standard Inria `point_cloud.ply` (exported to
`out/gaussians.ply`) with `gaussians.json` (count, SH degree, training statistics) and
`history.json` (the loss and the Gaussian count over the iterations).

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

from ...core.errors import InputError
from ...core.params import param
from ...core.stage import Stage, StageContext
from ...render import BACKGROUND_HELP, BackgroundChoice, background_rgb
from ...stages.ingest import ALPHA_BACKGROUND, read_manifest
from ...stages.sfm import read_sfm
from ...stages.split import read_split
from .config import TrainConfig

CHECKPOINT_SECONDS = float(os.environ.get("IBR_CHECKPOINT_SECONDS", "30"))
CHECKPOINT = "checkpoint.npz"
PHOTO_BACKGROUND = np.full(3, ALPHA_BACKGROUND / 255.0, np.float32)  # what cut-outs are stored over


@dataclass(frozen=True)
class GaussiansParams(TrainConfig):
    """The training schedule (pipeline.methods.gs.config.TrainConfig) and the training
    images' size."""

    resolution: float = param(1.0, "training image size as a fraction of the undistorted photos", gt=0, le=1)
    background: BackgroundChoice = param("auto", BACKGROUND_HELP + "; random: a new colour each training step (what auto does for cut-outs: photos with an alpha channel)")
    max_size: int = param(1600, "and at most this many pixels on the longest side, as the Inria code (0 = no limit)", ge=0)


def train_config(p: GaussiansParams) -> TrainConfig:
    names = {f.name for f in fields(TrainConfig)}
    return TrainConfig(**{k: v for k, v in asdict(p).items() if k in names})


def training_images(sfm_artifact, split_artifact, resolution: float, max_size: int = 0):
    """The training views' cameras, (H, W, 3) float32 photos, each downscaled as it is
    read by `resolution` and to at most `max_size` pixels (pipeline.io.images.working_scale),
    and their (H, W) float32 masks at that size (None: the capture has none)."""
    sfm = read_sfm(sfm_artifact)
    views = sfm.views(read_split(split_artifact).train, max_size=max_size, scale=resolution)
    cams = [c for c, _ in views]
    masks = [sfm.mask(c.name, c.width, c.height) for c in cams] if sfm.has_masks else None
    return cams, [img for _, img in views], masks


def save_checkpoint(path: Path, state: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".part.npz")
    np.savez(tmp, **state)
    os.replace(tmp, path)


HISTORY_EVERY = 10  # iterations per entry of the training history


def _resume(ctx: StageContext, new_trainer):
    """A trainer, resumed from the stage's checkpoint where there is a readable one.
    Returns (trainer, the iteration it resumed from, the history so far: (K, 3) rows of
    iteration, mean loss, Gaussian count)."""
    trainer = new_trainer()
    ckpt = ctx.scratch / CHECKPOINT if ctx.scratch else None
    empty = np.zeros((0, 3))
    if ckpt is None or not ckpt.is_file():
        return trainer, 0, empty
    try:
        with np.load(ckpt) as z:
            state = {k: z[k] for k in z.files}
        history = state.pop("history", empty)
        trainer.load_state(state)
    except (OSError, ValueError, KeyError) as e:
        ctx.warn(f"ignoring an unreadable checkpoint ({e}); training from the start")
        return new_trainer(), 0, empty
    ctx.info(f"resumed training from the checkpoint at iteration {trainer.step}")
    return trainer, trainer.step, history


def _train(ctx: StageContext, trainer, backend: str, history: np.ndarray) -> tuple[list[float], np.ndarray]:
    """Train to the last iteration, checkpointing every CHECKPOINT_SECONDS. Returns the
    losses of this run and the history (iteration, mean loss, count) every HISTORY_EVERY
    iterations, continued from `history`."""
    p: GaussiansParams = ctx.params
    ckpt = ctx.scratch / CHECKPOINT if ctx.scratch else None
    task = ctx.progress.task(f"training ({backend})", p.iterations)
    task.advance(trainer.step)
    last_ckpt = time.perf_counter()
    losses = []
    rows = [tuple(r) for r in history]
    while trainer.step < p.iterations:
        losses.append(trainer.train_step())
        task.advance(1, f"training ({backend}) {trainer.count:,} Gaussians, loss {np.mean(losses[-50:]):.4f}")
        if trainer.step % HISTORY_EVERY == 0 or trainer.step == p.iterations:
            rows.append((trainer.step, float(np.mean(losses[-HISTORY_EVERY:])), trainer.count))
        if ckpt is not None and time.perf_counter() - last_ckpt > CHECKPOINT_SECONDS and trainer.step < p.iterations:
            save_checkpoint(ckpt, {**trainer.state(), "history": np.array(rows, np.float64).reshape(-1, 3)})
            last_ckpt = time.perf_counter()
    task.done()
    return losses, np.array(rows, np.float64).reshape(-1, 3)


def run(ctx: StageContext) -> dict:
    from .model import init_from_points, write_ply
    from .rasterize import resolve_backend
    from .train import Trainer

    p: GaussiansParams = ctx.params
    sfm = read_sfm(ctx.inputs["sfm"])
    xyz, rgb, _ = sfm.points
    if len(xyz) < 4:
        raise InputError(f"gaussians: the SfM model has {len(xyz)} points; at least 4 are needed to initialise Gaussians")
    cams, images, masks = training_images(ctx.inputs["sfm"], ctx.inputs["split"], p.resolution, p.max_size)
    if not cams:
        raise InputError("gaussians: no training views (every view is held out)")
    extent = 1.1 * sfm.radius  # Inria: 1.1 x the cameras' distance from their centre
    try:
        backend = resolve_backend(p.backend)
    except RuntimeError as e:
        raise InputError(f"gaussians.backend={p.backend}: {e}; use backend=cpu or auto") from None

    detected = read_manifest(ctx.inputs["ingest"]).background
    rendered_background = background_rgb(p.background, detected)
    # Photos with masks (cut-outs) train on a new background colour each step unless one
    # is named: the Gaussians then cannot leave any of the background to the splats.
    random_background = p.background == "random" or (p.background == "auto" and masks is not None)
    training_background = None if random_background else rendered_background
    trainer, resumed_from, history = _resume(
        ctx, lambda: Trainer(
            train_config(p), init_from_points(xyz, rgb, p.sh_degree), cams, images, extent, training_background,
            masks=masks, photo_background=PHOTO_BACKGROUND,
        )
    )
    t0 = time.perf_counter()
    losses, history = _train(ctx, trainer, backend, history)
    seconds = time.perf_counter() - t0
    (ctx.out / "history.json").write_text(json.dumps(
        {"iteration": history[:, 0].astype(int).tolist(), "loss": history[:, 1].tolist(), "count": history[:, 2].astype(int).tolist()}
    ))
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
        "background": [float(v) for v in rendered_background],
        "training_background": "random" if training_background is None else [float(v) for v in training_background],
        "masks": masks is not None,
    }
    (ctx.out / "gaussians.json").write_text(json.dumps(report, indent=1))
    ctx.info(f"{trainer.count:,} Gaussians after {p.iterations} iterations, {seconds:.0f} s ({report['seconds_per_iteration']:.3f} s/iteration)")
    return {"count": trainer.count, "train_seconds": report["train_seconds"], "resumed_from": resumed_from}


def space_needed(inputs, params: GaussiansParams, source) -> int:
    """The .ply of at most max_gaussians (59 floats each) and a checkpoint of about three
    times that (parameters and Adam moments)."""
    return int(params.max_gaussians * 59 * 4 * 4)


STAGE = Stage(
    name="gaussians",
    version="2",
    params=GaussiansParams,
    needs=("sfm", "split", "ingest"),
    run=run,
    summary="train 3D Gaussians on the training views (CPU kernels or gsplat); Inria .ply",
    exports=(("point_cloud.ply", "gaussians.ply"),),
    space=space_needed,
)


def read_report(artifact) -> dict:
    """gaussians.json: count, SH degree, timings, the background rendered (RGB) and trained."""
    return json.loads(artifact.file("gaussians.json").read_text())


def read_history(artifact) -> dict:
    """history.json: {"iteration", "loss" (mean over the last HISTORY_EVERY steps), "count"}
    lists, one entry every HISTORY_EVERY iterations."""
    return json.loads(artifact.file("history.json").read_text())
