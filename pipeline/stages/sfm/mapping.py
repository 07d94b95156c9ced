"""Mapping a matched database into a model (incremental or global), and mending a
sequentially matched path that jumps across a symmetry (then closing its loops again,
loops.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...core.errors import InputError
from ...core.stage import StageContext
from ...geometry.camera import Camera, cameras_from_reconstruction
from .matching import match
from .params import SfmParams


def incremental_options(p: SfmParams, fixed_camera: bool):
    """pycolmap's IncrementalPipelineOptions for these parameters."""
    import pycolmap

    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = p.seed
    # Mapping's global adjustments are only a guide for registering more photos: the final
    # robust adjustment (refine) settles the poses. Rarer ones, each first over the points
    # that add coverage and in one round, leave the final poses as they were and take a
    # fraction of COLMAP's time (BENCHMARKS.md, "SfM at scale").
    opts.ba_global_frames_ratio = p.global_ba_ratio
    opts.ba_global_points_ratio = p.global_ba_ratio
    opts.ba_global_max_refinements = p.global_ba_refinements
    opts.mapper.ba_global_ignore_redundant_points3D = True
    if fixed_camera:
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        opts.mapper.abs_pose_refine_focal_length = False
        opts.mapper.abs_pose_refine_extra_params = False
    return opts


def map_database(ctx: StageContext, db: Path, images: Path, out: Path, fixed_camera: bool, num_photos: int, options=None):
    """Map the matched database into `out`; the model with the most registered images.
    options: the incremental mapper's options where not incremental_options' (benchmarks)."""
    import pycolmap

    p: SfmParams = ctx.params
    out.mkdir()
    if p.mapper == "incremental":
        opts = options if options is not None else incremental_options(p, fixed_camera)
        reg = ctx.progress.task("registering images", num_photos)
        recs = pycolmap.incremental_mapping(db, images, out, options=opts, next_image_callback=lambda: reg.advance())
        reg.done()
    else:
        opts = pycolmap.GlobalPipelineOptions()
        opts.random_seed = p.seed
        if fixed_camera:
            opts.mapper.bundle_adjustment.refine_focal_length = False
            opts.mapper.bundle_adjustment.refine_principal_point = False
            opts.mapper.bundle_adjustment.refine_extra_params = False
        task = ctx.progress.task("global mapping", None)
        recs = pycolmap.global_mapping(db, images, out, options=opts)
        task.done()
    if not recs:
        raise InputError(f"no model could be reconstructed from the {num_photos} photos (too few matches between them)")
    return max(recs.values(), key=lambda r: r.num_reg_images())


# Photos matched sequentially are taken to be in capture order (a video, a walk). Between
# two consecutive ones the camera should neither turn round nor leap: a turn over this many
# degrees together with a step over this many times the median step is a mis-registration.
JUMP_MIN_TURN_DEG = 90.0
JUMP_MIN_STEP_RATIO = 5.0
MEND_OVERLAP = 3


def path_jumps(cameras: list[Camera]) -> list[tuple[str, str, float]]:
    """(name, next name, turn in degrees) for each consecutive pair, in name order, where
    the camera turns by more than JUMP_MIN_TURN_DEG and moves more than JUMP_MIN_STEP_RATIO
    times the median step between consecutive cameras."""
    from ...geometry.transforms import rotation_angle_deg

    cams = sorted(cameras, key=lambda c: c.name)
    if len(cams) < 3:
        return []
    steps = np.linalg.norm(np.diff([c.center for c in cams], axis=0), axis=1)
    median = float(np.median(steps))
    out = []
    for a, b, step in zip(cams[:-1], cams[1:], steps):
        turn = rotation_angle_deg(a.R, b.R)
        if turn > JUMP_MIN_TURN_DEG and step > JUMP_MIN_STEP_RATIO * median:
            out.append((a.name, b.name, turn))
    return out


def mend_path_jumps(ctx: StageContext, db: Path, images: Path, work: Path, rec, fixed_camera: bool, num_photos: int):
    """Where the sequentially matched path jumps, match again with only the nearest
    MEND_OVERLAP neighbours and map again; keep that model when it jumps less and registers
    as many photos, and where its path is continuous, close its loops again (loops.py).
    Returns (reconstruction, how it was matched again: "" for the first one).

    Why: in a scene that looks alike from several sides (a can on a tiled floor, a
    symmetric building) photos a few frames apart can match across the symmetry, and one
    such pair is enough to put the rest of the sequence on the wrong side; fewer
    long-range pairs prevent it (DESIGN-NOTES.md)."""
    import pycolmap

    p: SfmParams = ctx.params
    jumps = path_jumps(cameras_from_reconstruction(rec))
    if not jumps:
        return rec, ""
    where = "the camera path jumps between consecutive photos: " + ", ".join(f"{a} -> {b} ({t:.0f} deg)" for a, b, t in jumps[:5])
    unmended = f"{where}; if the photos are in capture order, the poses there are probably wrong"
    if p.sequential_overlap <= MEND_OVERLAP:
        ctx.warn(unmended)
        return rec, ""
    ctx.info(f"{where}; matching again with {MEND_OVERLAP} neighbours")
    database = pycolmap.Database.open(str(db))
    database.clear_matches()
    database.clear_two_view_geometries()
    database.close()
    match(ctx, db, "sequential", MEND_OVERLAP)
    retry = map_database(ctx, db, images, work / "mapping_mended", fixed_camera, num_photos)
    retry_jumps = path_jumps(cameras_from_reconstruction(retry))
    if len(retry_jumps) < len(jumps) and retry.num_reg_images() >= rec.num_reg_images():
        if retry_jumps:
            ctx.warn(f"the camera path still jumps: {', '.join(f'{a} -> {b}' for a, b, _ in retry_jumps[:5])}")
            return retry, f"{MEND_OVERLAP} neighbours"
        ctx.info(f"matching with {MEND_OVERLAP} neighbours gave a continuous path")
        closed, loops = _with_loops_closed(ctx, db, images, work, retry, fixed_camera, num_photos)
        return closed, f"{MEND_OVERLAP} neighbours" + (f" and {loops} loop closures" if loops else "")
    ctx.warn(unmended)
    return rec, ""


def _with_loops_closed(ctx: StageContext, db: Path, images: Path, work: Path, rec, fixed_camera: bool, num_photos: int):
    """Returns (model, loop-closure pairs): `rec`, a continuous path, mapped again with the
    loop closures it explains (loops.close_loops) where that model is continuous too and
    registers as many photos; else (`rec`, 0)."""
    from .loops import close_loops

    closed, explained = close_loops(ctx, db, images, work, rec, fixed_camera, num_photos, gap=MEND_OVERLAP)
    if closed is None:
        return rec, 0
    if path_jumps(cameras_from_reconstruction(closed)) or closed.num_reg_images() < rec.num_reg_images():
        ctx.info("loop closures: the model mapped with them jumps or registers fewer photos; kept the one without")
        return rec, 0
    return closed, explained
