"""Features and verified matches into a COLMAP database.

SIFT per camera group (one size and one EXIF focal length), each camera seeded with its
EXIF focal length as a prior; then matching as `sfm.matcher` says: exhaustive up to
`exhaustive_max_images`, above it sequential with loop closures for photos in capture
order, image retrieval (retrieval.py) for the rest.
"""

from __future__ import annotations

from pathlib import Path

from ...core.errors import InputError
from ...core.stage import StageContext
from ..ingest import Manifest
from .params import SfmParams, parse_intrinsics


def match(ctx: StageContext, db: Path, matcher: str, overlap: int) -> None:
    """Match the database's photos exhaustively, or each with its `overlap` next ones by
    name ("sequential")."""
    import pycolmap

    task = ctx.progress.task(f"{matcher} matching", None)
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(db)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = overlap
        pycolmap.match_sequential(db, pairing_options=pairing)
    task.done()


def match_pairs(ctx: StageContext, db: Path, pairs_file: Path, what: str) -> None:
    """Match the image pairs listed in `pairs_file` (pairs already matched are skipped)."""
    import pycolmap

    task = ctx.progress.task(f"matching {what}", None)
    pycolmap.match_image_pairs(db, pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs_file))
    task.done()


def _choose_and_match(ctx: StageContext, db: Path, manifest: Manifest, work: Path) -> str:
    """Match the photos as `sfm.matcher` says (see SfmParams); returns what was done.
    Above the exhaustive limit, `auto` asks image retrieval whether the photos follow a
    path (pipeline.stages.sfm.retrieval)."""
    from . import retrieval

    p: SfmParams = ctx.params
    names = sorted(e.name for e in manifest.photos)
    num = len(names)
    matcher = "exhaustive" if p.matcher == "auto" and num <= p.exhaustive_max_images else p.matcher
    if matcher in ("exhaustive", "sequential"):
        match(ctx, db, matcher, p.sequential_overlap)
        return matcher
    task = ctx.progress.task("image retrieval (a vocabulary of the capture's features)", None)
    sim = retrieval.similarities(retrieval.database_descriptors(db, names), seed=p.seed)
    task.done()
    ordered = manifest.source_kind == "video" or retrieval.is_ordered(sim)
    if matcher == "auto" and ordered:
        match(ctx, db, "sequential", p.sequential_overlap)
        loops = retrieval.loop_pairs(sim, min_gap=2 * p.sequential_overlap)
        if loops:
            n = retrieval.write_pairs(work / "loop_pairs.txt", names, loops)
            match_pairs(ctx, db, work / "loop_pairs.txt", f"{n} loop-closure candidates")
        return "sequential + loop closures"
    n = retrieval.write_pairs(work / "retrieval_pairs.txt", names, retrieval.retrieval_pairs(sim, p.retrieval_neighbors))
    match_pairs(ctx, db, work / "retrieval_pairs.txt", f"{n} retrieved pairs")
    return "retrieval"


def reader_options(p: SfmParams, manifest: Manifest):
    """pycolmap's image reader options: the camera model and, when the intrinsics are
    given, their values scaled to the ingested photos. Returns (options, fixed camera)."""
    import pycolmap

    intr = parse_intrinsics(p.intrinsics)
    reader = pycolmap.ImageReaderOptions()
    model = p.camera_model if p.camera_model != "auto" else ("PINHOLE" if intr else "SIMPLE_RADIAL")
    reader.camera_model = model
    if manifest.masks_dir is not None:
        reader.mask_path = str(manifest.masks_dir)  # no features where a photo is transparent
    if intr:
        if len(manifest.sizes) > 1:
            raise InputError("--intrinsics fixes one camera, but the photos come in several sizes")
        e0 = manifest.photos[0]
        sx, sy = e0.width / e0.source_width, e0.height / e0.source_height
        fx, fy, cx, cy = intr[0] * sx, intr[1] * sy, intr[2] * sx, intr[3] * sy
        if model == "PINHOLE":
            reader.camera_params = f"{fx},{fy},{cx},{cy}"
        elif model == "SIMPLE_PINHOLE":
            reader.camera_params = f"{(fx + fy) / 2},{cx},{cy}"
        else:
            raise InputError(f"--intrinsics needs camera model PINHOLE or SIMPLE_PINHOLE, not {model}")
    return reader, intr is not None


def camera_groups(manifest: Manifest) -> dict[tuple[int, int, float | None], list[str]]:
    """Photos that share a camera: one size and one EXIF focal length (to 0.5 %; phones
    switch lenses between photos of one size), or one size without EXIF."""
    groups: dict[tuple[int, int, float | None], list[str]] = {}
    for e in manifest.photos:
        f = None if e.focal_px is None else float(f"{e.focal_px:.3g}")
        groups.setdefault((e.width, e.height, f), []).append(e.name)
    return groups


def _extract(ctx: StageContext, db: Path, images: Path, manifest: Manifest, reader, fixed_camera: bool) -> dict:
    """SIFT features of every photo into the database, one camera per camera group. Each
    camera then gets the EXIF focal length of its photos as a prior, or, without one, the
    default focal length (1.2 x the longest side) and no prior, whatever EXIF COLMAP
    itself read (our EXIF check decides which focal lengths to trust). Returns {camera_id:
    EXIF focal length in px}."""
    import pycolmap

    p: SfmParams = ctx.params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = p.max_image_size
    extraction.sift.max_num_features = p.max_features
    # Affine-adapted, domain-size-pooled SIFT: more accurate keypoints (BENCHMARKS.md, SfM).
    extraction.sift.estimate_affine_shape = p.accurate_features
    extraction.sift.domain_size_pooling = p.accurate_features
    groups = camera_groups(manifest)
    task = ctx.progress.task("extracting features", len(manifest.photos))
    for group in groups.values():
        pycolmap.extract_features(
            db, images, image_names=group, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader, extraction_options=extraction
        )
        task.advance(len(group))
    task.done()
    return {} if fixed_camera else _set_focal_priors(db, groups)


def match_into_database(ctx: StageContext, db: Path, manifest: Manifest, work: Path, reader, fixed_camera: bool) -> tuple[dict, str]:
    """The features of every photo and their verified matches into the database `db`, as
    the stage makes them (reader, fixed_camera: reader_options). Returns the focal-length
    priors ({camera_id: focal in pixels}) and a description of the matching used."""
    priors = _extract(ctx, db, manifest.images_dir, manifest, reader, fixed_camera)
    return priors, _choose_and_match(ctx, db, manifest, work)


def _set_focal_priors(db: Path, groups: dict) -> dict:
    """Write each group's focal length into its database camera; returns {camera_id:
    EXIF focal length in px} of the cameras that have one."""
    import pycolmap

    database = pycolmap.Database.open(str(db))
    priors = {}
    try:
        camera_of = {im.name: im.camera_id for im in database.read_all_images()}
        for (w, h, focal), names in groups.items():
            cam = database.read_camera(camera_of[names[0]])
            params = list(cam.params)
            for i in cam.focal_length_idxs():
                params[i] = focal if focal is not None else 1.2 * max(w, h)
            cam.params = params
            cam.has_prior_focal_length = focal is not None
            database.update_camera(cam)
            if focal is not None:
                priors[cam.camera_id] = float(focal)
    finally:
        database.close()
    return priors
