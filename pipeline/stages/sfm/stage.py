"""sfm: structure from motion with pycolmap, undistorted to PINHOLE, plus a scene frame.

Feature extraction (SIFT), matching (exhaustive up to `exhaustive_max_images`; beyond it
sequential with loop closures for photos in capture order, image retrieval for the rest:
retrieval.py), incremental (default) or global mapping, the
largest model kept, then a final bundle adjustment under a robust loss; unless the
intrinsics are given it also refines the principal point when that is well determined
(pycolmap keeps it at the image centre; DESIGN-NOTES.md says why that matters). See
refine.py.

An ingested COLMAP project (`images/` + `sparse/0/`) is imported instead of
reconstructed.

Output::

    sparse/0/          undistorted PINHOLE model (COLMAP binary; opens in COLMAP's GUI)
    images/            undistorted images, named as in the model, at most photo_max_size pixels
    masks/             their masks (<name>.png, uint8, 255 opaque) where the photos had alpha
    raw_sparse/0/      the model before undistortion
    scene.json         normalized scene frame: centre, up, radius, normalized_from_world (4x4)
    transforms.json    nerfstudio-style cameras (OpenGL camera axes)
    report.json        registered / unregistered images, reprojection error, matcher, the final
                       adjustment's decisions (focal lengths held, principal point), the
                       look-alike check (nearby photos that disagree: look_alike.py), timings
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Literal

import numpy as np

from ...core.cache import Artifact
from ...core.errors import InputError
from ...core.params import ParamError, Params, param
from ...core.stage import Stage, StageContext
from ...geometry.camera import Camera, cameras_from_reconstruction, opengl_c2w
from ...io import glog
from ...io.colmap import model_points, point_visibility, read_model
from ..ingest import Manifest, read_manifest
from .look_alike import LookAlikeCheck, check_reconstruction
from .refine import RefineOptions, refine

Matcher = Literal["auto", "exhaustive", "sequential", "retrieval"]
Mapper = Literal["incremental", "global"]
Loss = Literal["cauchy", "soft_l1", "huber", "trivial"]


@dataclass(frozen=True)
class SfmParams(Params):
    camera_model: str = param("auto", "COLMAP camera model, or auto: PINHOLE when intrinsics are given, else SIMPLE_RADIAL")
    intrinsics: str = param("", "known intrinsics 'fx,fy,cx,cy' in pixels of the original photos, or a K.txt path; fixes the camera; empty: estimated")
    matcher: Matcher = param("auto", "feature matching: auto is exhaustive up to exhaustive_max_images; above, sequential with loop closures for photos in capture order (a video, or names that follow the path), else retrieval")
    exhaustive_max_images: int = param(60, "captures up to this many photos are matched exhaustively", ge=2)
    sequential_overlap: int = param(10, "sequential matching: each photo is matched with this many next ones", ge=1)
    retrieval_neighbors: int = param(25, "retrieval matching: each photo is matched with this many most similar ones (a vocabulary built from the capture)", ge=2)
    mapper: Mapper = param("incremental", "incremental (COLMAP) or global (GLOMAP) mapping")
    global_ba_ratio: float = param(1.4, "incremental mapping adjusts the whole model each time it has grown by this factor in photos or points (COLMAP's default: 1.1); the final robust adjustment follows either way", gt=1.0)
    global_ba_refinements: int = param(1, "rounds of each of incremental mapping's whole-model adjustments, retriangulating and filtering between them (COLMAP's default: up to 5)", ge=1)
    refine_principal_point: Literal["auto", "on", "off"] = param("auto", "refine the principal point in the final bundle adjustment: auto keeps it when well determined")
    refine_loss: Loss = param("cauchy", "robust loss of the final bundle adjustment; trivial is plain least squares")
    refine_loss_scale: float = param(1.0, "residual in pixels where the robust loss starts to discount", gt=0)
    max_features: int = param(8192, "SIFT features per photo", ge=100)
    max_image_size: int = param(1600, "features are extracted from the photo downscaled to at most this many pixels on its longest side (keypoints in full-size pixels)", ge=256)
    accurate_features: bool = param(True, "affine-adapted, domain-size-pooled SIFT (DSP-SIFT): slower extraction, better poses")
    photo_max_size: int = param(1600, "the undistorted photos (and their PINHOLE cameras) are stored at most this many pixels on their longest side, the largest size a later stage reads by default; 0: the size of the input photos", ge=0)
    seed: int = param(0, "random seed of RANSAC and mapping")

    def check(self) -> None:
        if 0 < self.photo_max_size < 64:
            raise ParamError("photo_max_size", str(self.photo_max_size), "must be 0 (the input size) or at least 64 pixels")
        try:
            parse_intrinsics(self.intrinsics)
        except InputError as e:
            raise ParamError("intrinsics", self.intrinsics, str(e)) from None


def parse_intrinsics(text: str) -> tuple[float, float, float, float] | None:
    """'fx,fy,cx,cy' or a K.txt path -> (fx, fy, cx, cy); '' -> None."""
    if not text:
        return None
    p = Path(text)
    if p.suffix.lower() == ".txt" or p.is_file():
        if not p.is_file():
            raise InputError(f"intrinsics file {p} does not exist")
        vals = [float(v) for v in p.read_text().replace(",", " ").split()]
        if len(vals) == 9:
            K = np.array(vals).reshape(3, 3)
            return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        if len(vals) == 4:
            return tuple(vals)  # type: ignore[return-value]
        raise InputError(f"intrinsics file {p}: expected a 3x3 matrix or fx fy cx cy, found {len(vals)} numbers")
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"intrinsics {text!r}: expected fx,fy,cx,cy") from None
    if len(vals) != 4 or min(vals[0], vals[1]) <= 0:
        raise InputError(f"intrinsics {text!r}: expected fx,fy,cx,cy with positive focal lengths")
    return tuple(vals)  # type: ignore[return-value]


def _match(ctx: StageContext, db: Path, matcher: str, overlap: int) -> None:
    import pycolmap

    task = ctx.progress.task(f"{matcher} matching", None)
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(db)
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = overlap
        pycolmap.match_sequential(db, pairing_options=pairing)
    task.done()


def _match_pairs(ctx: StageContext, db: Path, pairs_file: Path, what: str) -> None:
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
        _match(ctx, db, matcher, p.sequential_overlap)
        return matcher
    task = ctx.progress.task("image retrieval (a vocabulary of the capture's features)", None)
    sim = retrieval.similarities(retrieval.database_descriptors(db, names), seed=p.seed)
    task.done()
    ordered = manifest.source_kind == "video" or retrieval.is_ordered(sim)
    if matcher == "auto" and ordered:
        _match(ctx, db, "sequential", p.sequential_overlap)
        loops = retrieval.loop_pairs(sim, min_gap=2 * p.sequential_overlap)
        if loops:
            n = retrieval.write_pairs(work / "loop_pairs.txt", names, loops)
            _match_pairs(ctx, db, work / "loop_pairs.txt", f"{n} loop-closure candidates")
        return "sequential + loop closures"
    n = retrieval.write_pairs(work / "retrieval_pairs.txt", names, retrieval.retrieval_pairs(sim, p.retrieval_neighbors))
    _match_pairs(ctx, db, work / "retrieval_pairs.txt", f"{n} retrieved pairs")
    return "retrieval"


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


def _mend_path_jumps(ctx: StageContext, db: Path, images: Path, work: Path, rec, fixed_camera: bool, num_photos: int):
    """Where the sequentially matched path jumps, match again with only the nearest
    MEND_OVERLAP neighbours and map again; keep that model when it jumps less and registers
    as many photos. Returns (reconstruction, whether it is the re-matched one).

    Why: in a scene that looks alike from several sides (a can on a tiled floor, a
    symmetric building) photos a few frames apart can match across the symmetry, and one
    such pair is enough to put the rest of the sequence on the wrong side; fewer
    long-range pairs prevent it (DESIGN-NOTES.md)."""
    import pycolmap

    p: SfmParams = ctx.params
    jumps = path_jumps(cameras_from_reconstruction(rec))
    if not jumps:
        return rec, False
    where = "the camera path jumps between consecutive photos: " + ", ".join(f"{a} -> {b} ({t:.0f} deg)" for a, b, t in jumps[:5])
    unmended = f"{where}; if the photos are in capture order, the poses there are probably wrong"
    if p.sequential_overlap <= MEND_OVERLAP:
        ctx.warn(unmended)
        return rec, False
    ctx.info(f"{where}; matching again with {MEND_OVERLAP} neighbours")
    database = pycolmap.Database.open(str(db))
    database.clear_matches()
    database.clear_two_view_geometries()
    database.close()
    _match(ctx, db, "sequential", MEND_OVERLAP)
    retry = map_database(ctx, db, images, work / "mapping_mended", fixed_camera, num_photos)
    retry_jumps = path_jumps(cameras_from_reconstruction(retry))
    if len(retry_jumps) < len(jumps) and retry.num_reg_images() >= rec.num_reg_images():
        if retry_jumps:
            ctx.warn(f"the camera path still jumps: {', '.join(f'{a} -> {b}' for a, b, _ in retry_jumps[:5])}")
        else:
            ctx.info(f"matching with {MEND_OVERLAP} neighbours gave a continuous path")
        return retry, True
    ctx.warn(unmended)
    return rec, False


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


def _reconstruct(ctx: StageContext, manifest: Manifest, work: Path):
    """Features, matching, mapping and the final robust bundle adjustment. Returns the
    reconstruction, a description of the matching used and what the final adjustment
    decided (refine's outcome)."""
    import pycolmap

    p: SfmParams = ctx.params
    images = manifest.images_dir
    num = len(manifest.photos)
    reader, fixed_camera = reader_options(p, manifest)
    pycolmap.set_random_seed(p.seed)  # RANSAC in two-view verification
    db = work / "database.db"
    focal_priors, matcher = match_into_database(ctx, db, manifest, work, reader, fixed_camera)
    rec = map_database(ctx, db, images, work / "mapping", fixed_camera, num)
    if matcher.startswith("sequential"):
        rec, mended = _mend_path_jumps(ctx, db, images, work, rec, fixed_camera, num)
        if mended:
            matcher = f"sequential, then {MEND_OVERLAP} neighbours (the path jumped)"
    task = ctx.progress.task(f"final bundle adjustment ({p.refine_loss} loss)", None)
    opts = RefineOptions(
        loss=p.refine_loss, loss_scale=p.refine_loss_scale, refine_intrinsics=not fixed_camera, principal_point=p.refine_principal_point,
        focal_priors=focal_priors,
    )
    outcome = {}
    rec = refine(rec, opts, info=ctx.info, outcome=outcome)
    task.done()
    return rec, matcher, outcome


def check_imported_model(rec, where: Path) -> None:
    """Refuse a COLMAP model that no reconstruction could have produced: image names that
    leave the images folder, poses or points that are not finite, tracks that name images
    or keypoints the model does not have."""
    for image in rec.images.values():
        name = image.name
        if name.startswith("/") or ".." in Path(name).parts or any(ord(ch) < 32 for ch in name):
            raise InputError(f"COLMAP model {where}: image name {name!r} is not a path inside images/")
        if image.has_pose:
            pose = image.cam_from_world()
            if not (np.all(np.isfinite(pose.rotation.quat)) and np.all(np.isfinite(pose.translation))):
                raise InputError(f"COLMAP model {where}: image {name!r} has a pose that is not finite")
    for cam in rec.cameras.values():
        if not np.all(np.isfinite(cam.params)) or cam.width <= 0 or cam.height <= 0:
            raise InputError(f"COLMAP model {where}: camera {cam.camera_id} has parameters that are not finite or a size of zero")
    for pid, point in rec.points3D.items():
        if not np.all(np.isfinite(point.xyz)):
            raise InputError(f"COLMAP model {where}: 3D point {pid} is not finite")
        for el in point.track.elements:
            image = rec.images[el.image_id] if el.image_id in rec.images else None
            if image is None or el.point2D_idx >= len(image.points2D):
                raise InputError(f"COLMAP model {where}: 3D point {pid} is seen in image {el.image_id}, keypoint {el.point2D_idx}, which the model does not have; the points file does not match the images")


def _import_model(ctx: StageContext, manifest: Manifest):
    """Read an ingested COLMAP project's model and rename/rescale it to the ingested images."""
    try:
        rec = read_model(manifest.colmap_model)
    except Exception as e:  # noqa: BLE001 - pycolmap reports a bad file as a RuntimeError or ValueError
        raise InputError(f"COLMAP model in {manifest.colmap_model}: cannot be read ({e})") from None
    check_imported_model(rec, manifest.colmap_model)
    by_source = {e.source: e for e in manifest.photos}
    rescaled: set[int] = set()
    for image in list(rec.images.values()):
        e = by_source.get(image.name)
        if e is None:
            continue
        image.name = e.name
        cam = rec.cameras[image.camera_id]
        if image.camera_id not in rescaled and (cam.width, cam.height) != (e.width, e.height):
            cam.rescale(e.width, e.height)
            rec.cameras[image.camera_id] = cam
        rescaled.add(image.camera_id)
    missing = sorted({im.name for im in rec.images.values()} - {e.name for e in manifest.photos})
    if missing:
        ctx.warn(f"{len(missing)} image(s) of the imported model are not in images/: {', '.join(missing[:5])}")
        for image_id in [i for i, im in rec.images.items() if im.name in missing]:
            if rec.images[image_id].has_pose:
                rec.deregister_frame(rec.images[image_id].frame_id)
    return rec


def scene_frame(cameras: list[Camera], points: np.ndarray) -> dict:
    """A normalized frame: centre of interest, up vector and radius.

    up: the mean of the cameras' up directions (-y in OpenCV axes). centre: the median
    of the 3D points in front of the cameras (the camera centroid when there are none).
    radius: the 90th percentile of camera distances from the centre.
    normalized_from_world: (4, 4) similarity taking the centre to 0, up to +z, radius to 1.
    """
    centers = np.array([c.center for c in cameras])
    up = -np.mean([c.R[1] for c in cameras], axis=0)
    up /= max(np.linalg.norm(up), 1e-12)
    center = np.median(points, axis=0) if len(points) >= 10 else centers.mean(axis=0)
    radius = float(np.percentile(np.linalg.norm(centers - center, axis=1), 90))
    if radius < 1e-9:
        radius = float(np.percentile(np.linalg.norm(points - center, axis=1), 90)) if len(points) else 1.0
    z = up
    x = np.cross(np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    s = 1.0 / max(radius, 1e-12)
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = -s * R @ center
    extent = float(np.max(np.linalg.norm(centers[:, None] - centers[None], axis=-1))) if len(centers) > 1 else 0.0
    return {
        "center": center.tolist(),
        "up": up.tolist(),
        "radius": radius,
        "camera_extent": extent,
        "normalized_from_world": M.tolist(),
    }


def transforms_json(cameras: list[Camera]) -> dict:
    """nerfstudio-style transforms.json (OpenGL camera axes, per-frame intrinsics)."""
    frames = []
    for c in cameras:
        frames.append(
            {
                "file_path": f"images/{c.name}",
                "transform_matrix": opengl_c2w(c).tolist(),
                "fl_x": c.K[0, 0],
                "fl_y": c.K[1, 1],
                "cx": c.K[0, 2],
                "cy": c.K[1, 2],
                "w": c.width,
                "h": c.height,
            }
        )
    c0 = cameras[0]
    return {
        "camera_model": "OPENCV",
        "fl_x": c0.K[0, 0],
        "fl_y": c0.K[1, 1],
        "cx": c0.K[0, 2],
        "cy": c0.K[1, 2],
        "w": c0.width,
        "h": c0.height,
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": frames,
    }


def _check_registered(ctx: StageContext, names: list[str], rec) -> tuple[list[str], list[str]]:
    """(registered, unregistered) photo names; too few registered is an input error."""
    registered = sorted(im.name for im in rec.images.values() if im.has_pose)
    unregistered = sorted(set(names) - set(registered))
    if len(registered) < 3:
        raise InputError(
            f"sfm: only {len(registered)} of {len(names)} photos could be registered; they may not overlap enough"
        )
    if unregistered:
        msg = f"{len(unregistered)} of {len(names)} photos not registered: {', '.join(unregistered[:10])}" + (
            " ..." if len(unregistered) > 10 else ""
        )
        if len(registered) < 0.8 * len(names):
            ctx.warn(msg + " (under 80 % registered: do the photos show one scene?)")
        else:
            ctx.info(msg)
    return registered, unregistered


def _check_look_alike(ctx: StageContext, rec, images: Path) -> LookAlikeCheck:
    """Compare nearby photos where the model says they see the same surface; warn, naming
    the pairs, where they disagree (a scene that looks alike from several sides,
    registered with photos on the wrong side)."""
    task = ctx.progress.task("checking nearby photos against each other", None)
    check = check_reconstruction(rec, lambda name: images / name)
    task.done()
    bad = check.conflicts
    if bad:
        pairs = ", ".join(f"{p.a} / {p.b} ({p.disagreement:.0%} of {p.points} points)" for p in bad[:5])
        ctx.warn(
            f"{len(bad)} pairs of nearby photos look different where the model says they see the same surface: {pairs}"
            + (" ..." if len(bad) > 5 else "")
            + ". The scene probably looks alike from several sides (a box, a can, a symmetric building) and some photos"
            " are registered on the wrong side; the poses, and every method's views, are then wrong. Photos that show"
            " what tells the sides apart (a label, the top, the surroundings) help; so does removing the photos named."
        )
    return check


def _undistort(ctx: StageContext, rec, images: Path, registered: list[str], work: Path, masks: Path | None):
    """Write raw_sparse/0, then the undistorted PINHOLE model to sparse/0 and its images to
    images/ (their masks to masks/, where the photos have them), at most `photo_max_size`
    pixels on their longest side. Returns the undistorted reconstruction."""
    import pycolmap

    from .undistort import undistort_photos

    raw = ctx.out / "raw_sparse" / "0"
    raw.mkdir(parents=True)
    rec.write_binary(str(raw))
    und = work / "undistorted"
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = ctx.params.photo_max_size or -1
    # COLMAP writes the undistorted model (cameras rescaled to photo_max_size, keypoints
    # with them) for every registered image, whichever photos it is asked to warp: it
    # warps one, and undistort.py all of them at the working size (it says why).
    pycolmap.undistort_images(str(und), str(raw), str(images), image_names=registered[:1], undistort_options=options)
    sparse = ctx.out / "sparse" / "0"
    sparse.mkdir(parents=True)
    for f in (und / "sparse").iterdir():
        shutil.move(str(f), str(sparse / f.name))
    und_rec = read_model(sparse)
    if und_rec.num_reg_images() != len(registered):
        raise RuntimeError(f"the undistorted model holds {und_rec.num_reg_images()} images, the model {len(registered)}")
    task = ctx.progress.task("undistorting the photos", len(registered))
    undistort_photos(
        rec, und_rec, images, ctx.out / "images", work / "warp_maps", masks, ctx.out / "masks" if masks is not None else None,
        progress=lambda: task.advance(1),
    )
    task.done()
    return und_rec


def run(ctx: StageContext) -> dict:
    glog.quiet()
    manifest = read_manifest(ctx.inputs["ingest"])
    work = ctx.out / ".work"
    work.mkdir()
    t0 = time.perf_counter()
    if manifest.source_kind == "colmap":
        rec, matcher, adjustment = _import_model(ctx, manifest), "imported", {}
    else:
        rec, matcher, adjustment = _reconstruct(ctx, manifest, work)
    t_map = time.perf_counter() - t0
    names = [e.name for e in manifest.photos]
    registered, unregistered = _check_registered(ctx, names, rec)
    look_alike = _check_look_alike(ctx, rec, manifest.images_dir)
    und_rec = _undistort(ctx, rec, manifest.images_dir, registered, work, manifest.masks_dir)
    shutil.rmtree(work)

    cams = cameras_from_reconstruction(und_rec)
    xyz, _, _ = model_points(und_rec)
    (ctx.out / "scene.json").write_text(json.dumps(scene_frame(cams, xyz), indent=1))
    (ctx.out / "transforms.json").write_text(json.dumps(transforms_json(cams), indent=1))
    report = {
        "registered": registered,
        "unregistered": unregistered,
        "num_points3D": int(len(xyz)),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "matcher": matcher,
        "final_adjustment": adjustment,
        "look_alike": look_alike.to_json(),
        "mapping_seconds": round(t_map, 3),
        "cameras": [
            {"camera_id": int(cid), "model": c.model_name, "params": [float(v) for v in c.params], "width": c.width, "height": c.height}
            for cid, c in rec.cameras.items()
        ],
    }
    (ctx.out / "report.json").write_text(json.dumps(report, indent=1))
    ctx.info(f"{len(registered)}/{len(names)} photos registered, {len(xyz)} points, reprojection error {report['mean_reprojection_error_px']:.3f} px")
    return {"registered": len(registered), "total": len(names), "points": int(len(xyz))}


def space_needed(inputs, params: SfmParams, source) -> int:
    """The matching database (about 6 MB a photo at 8192 features) while it works, and
    the undistorted photos (about 1.5 x the ingested ones) with the models."""
    from ...core.cache import folder_size

    photos = read_manifest(inputs["ingest"]).photos
    return int(2.5 * folder_size(inputs["ingest"].path) + len(photos) * 6 * 2**20 * params.max_features / 8192)


STAGE = Stage(
    name="sfm",
    version="10",
    params=SfmParams,
    needs=("ingest",),
    run=run,
    summary="pycolmap features, matching and mapping; undistorted PINHOLE model and scene frame",
    exports=(("sparse", "sparse"), ("transforms.json", "transforms.json")),
    isolated=True,
    space=space_needed,
)


@dataclass(frozen=True)
class SceneFrame:
    """The scene's normalized frame (scene.json): centre of interest (3,), up (3,) unit,
    radius (the 90th percentile of camera distances from the centre, scene units),
    camera_extent (largest distance between two cameras) and normalized_from_world (4, 4),
    the similarity taking the centre to 0, up to +z and the radius to 1."""

    center: np.ndarray
    up: np.ndarray
    radius: float
    camera_extent: float
    normalized_from_world: np.ndarray

    def to_json(self) -> dict:
        return {
            "center": self.center.tolist(),
            "up": self.up.tolist(),
            "radius": self.radius,
            "camera_extent": self.camera_extent,
            "normalized_from_world": self.normalized_from_world.tolist(),
        }


class SfmScene:
    """The typed contents of an sfm artifact: the undistorted model, its photos and frame.

    cameras: registered cameras (PINHOLE, at the undistorted photos' size), sorted by name.
    """

    def __init__(self, artifact: Artifact):
        self.artifact = artifact

    @cached_property
    def reconstruction(self):
        """The undistorted pycolmap Reconstruction (sparse/0)."""
        return read_model(self.artifact.file("sparse/0"))

    @cached_property
    def cameras(self) -> list[Camera]:
        return cameras_from_reconstruction(self.reconstruction)

    def camera(self, name: str) -> Camera:
        return self.cameras_by_name[name]

    @cached_property
    def cameras_by_name(self) -> dict[str, Camera]:
        return {c.name: c for c in self.cameras}

    @cached_property
    def frame(self) -> SceneFrame:
        d = json.loads(self.artifact.file("scene.json").read_text())
        return SceneFrame(
            np.asarray(d["center"], float), np.asarray(d["up"], float), float(d["radius"]),
            float(d.get("camera_extent", 0.0)), np.asarray(d["normalized_from_world"], float),
        )

    @property
    def radius(self) -> float:
        return self.frame.radius

    @cached_property
    def report(self) -> dict:
        """report.json: registered / unregistered names, points, reprojection error, matcher."""
        return json.loads(self.artifact.file("report.json").read_text())

    @property
    def registered(self) -> list[str]:
        return list(self.report["registered"])

    @cached_property
    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) xyz float64, (N, 3) uint8 rgb, (N,) track length of the 3D points."""
        return model_points(self.reconstruction)

    @cached_property
    def visibility(self) -> dict[str, np.ndarray]:
        """Image name -> indices into `points` of the 3D points it observes."""
        return point_visibility(self.reconstruction)

    def image_path(self, name: str) -> Path:
        """The undistorted photo of a registered image."""
        return self.artifact.file("images/" + name)

    def image(self, name: str) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1] of an undistorted photo."""
        from ...io.images import read_rgb_float

        return read_rgb_float(self.image_path(name))

    def iter_views(self, names, max_size: int = 0, scale: float = 1.0):
        """(camera, (H, W, 3) float32 photo) of the registered images among `names`, by
        name, one at a time: each photo downscaled by `scale` and to at most `max_size`
        pixels on its longest side (0: no limit), its camera scaled with it."""
        import cv2

        from ...io.images import working_scale

        wanted = set(names)
        for c in self.cameras:
            if c.name not in wanted:
                continue
            img = self.image(c.name)
            s = working_scale(c.width, c.height, scale, max_size)
            if s < 1:
                w, h = max(1, round(c.width * s)), max(1, round(c.height * s))
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
                c = c.scaled(w, h)
            yield c, img

    @property
    def has_masks(self) -> bool:
        """Whether the photos carry masks (they had alpha channels; masks/<name>.png)."""
        return self.artifact.file("masks").is_dir()

    def mask(self, name: str, width: int | None = None, height: int | None = None) -> np.ndarray | None:
        """(H, W) float32 opacity in [0, 1] of an undistorted photo (1: the subject), at
        width x height when given (area-averaged); None when the capture has no masks."""
        import cv2

        if not self.has_masks:
            return None
        m = cv2.imread(str(self.artifact.file(f"masks/{name}.png")), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise FileNotFoundError(f"the mask of {name} is missing from {self.artifact.path}")
        m = m.astype(np.float32) / 255.0
        if width is not None and (m.shape[1], m.shape[0]) != (width, height):
            m = cv2.resize(m, (width, height), interpolation=cv2.INTER_AREA)
        return m

    def views(self, names, max_size: int = 0, scale: float = 1.0) -> list[tuple[Camera, np.ndarray]]:
        """list(iter_views(...)): every photo is downscaled as it is read, so only the
        working copies are ever held."""
        return list(self.iter_views(names, max_size, scale))


def read_sfm(artifact: Artifact) -> SfmScene:
    return SfmScene(artifact)
