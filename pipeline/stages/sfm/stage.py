"""sfm: structure from motion with pycolmap, undistorted to PINHOLE, plus a scene frame.

The stage in order, each step in its module:

    matching.py     SIFT features and verified matches into a COLMAP database: exhaustive
                    up to `exhaustive_max_images`, above it sequential with loop closures
                    for photos in capture order, image retrieval (retrieval.py) for the rest
    mapping.py      incremental (default) or global mapping, the largest model kept; a
                    sequentially matched path that jumps is matched again and mapped again
    refine.py       the final bundle adjustment under a robust loss; unless the intrinsics
                    are given it also refines the principal point when that is well
                    determined (pycolmap keeps it at the image centre; DESIGN-NOTES.md says
                    why that matters)
    look_alike.py   nearby photos compared where the model says they see one surface; where
                    they conflict, sides.py chooses each photo's side, the pairs matched
                    across the sides are dropped and the database is mapped again
    undistort.py    the photos warped into PINHOLE cameras at the working size
    scene.py        the scene frame, transforms.json, and SfmScene, the artifact's reader
    params.py       SfmParams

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
                       look-alike check (nearby photos that disagree: look_alike.py) and its mending, timings
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np

from ...core.errors import InputError
from ...core.stage import Stage, StageContext
from ...geometry.camera import cameras_from_reconstruction
from ...io import glog
from ...io.colmap import model_points, read_model
from ..ingest import Manifest, read_manifest
from .look_alike import LookAlikeCheck, LookAlikeOptions, View, check_views, views_of_reconstruction
from .mapping import map_database, mend_path_jumps, path_jumps
from .matching import match_into_database, reader_options
from .params import SfmParams
from .refine import RefineOptions, refine
from .scene import scene_frame, transforms_json


def _reconstruct(ctx: StageContext, manifest: Manifest, work: Path):
    """Features, matching, mapping and the final robust bundle adjustment, then the
    look-alike check, mending the model where it finds conflicts. Returns the
    reconstruction, a description of the matching used, what the final adjustment decided
    (refine's outcome) and the check."""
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
        rec, mended = mend_path_jumps(ctx, db, images, work, rec, fixed_camera, num)
        if mended:
            matcher = f"sequential, then {mended} (the path jumped)"
    task = ctx.progress.task(f"final bundle adjustment ({p.refine_loss} loss)", None)
    opts = RefineOptions(
        loss=p.refine_loss, loss_scale=p.refine_loss_scale, refine_intrinsics=not fixed_camera, principal_point=p.refine_principal_point,
        focal_priors=focal_priors,
    )
    outcome = {}
    rec = refine(rec, opts, info=ctx.info, outcome=outcome)
    task.done()
    views = _read_views(ctx, rec, images)
    check = _look_alike(ctx, views)
    if check.conflicts and p.mend_look_alike:
        rec, check, outcome = _mend_sides(ctx, db, images, work, rec, views, check, outcome, fixed_camera, num, opts, matcher.startswith("sequential"))
    return rec, matcher, outcome, check


MEND_SIDES_ROUNDS = 2


def _jumps(rec) -> list:
    """Where the camera path of `rec` jumps between consecutive photos (mapping.path_jumps)."""
    return path_jumps(cameras_from_reconstruction(rec))


def _mend_sides(ctx: StageContext, db: Path, images: Path, work: Path, rec, views: tuple[list[View], np.ndarray], check: LookAlikeCheck,
                outcome: dict, fixed_camera: bool, num_photos: int, opts: RefineOptions, in_capture_order: bool = False):
    """Where the look-alike check finds conflicts: each photo's side chosen from how
    nearby photos compare (sides.py), the verified pairs that contradict the sides dropped,
    the database mapped again and adjusted, up to MEND_SIDES_ROUNDS times. A model is kept
    when it registers as many photos, the check finds fewer conflicts in it and the side
    comparison puts fewer photos apart (both evidences must agree that it is better: the
    side comparison alone is noisy on real photos) and, for photos in capture order
    (`in_capture_order`: matched sequentially), its camera path jumps no more often
    (mapping.path_jumps). Returns (reconstruction, its check, its final adjustment's
    outcome); check.mend records what was done. `views`: rec's photos and points as
    _read_views gives them."""
    from .sides import SideOptions, drop_pairs, pairs_across_sides, sides_of_views

    side_opts = SideOptions()

    def apart(model_views) -> tuple[dict[str, int], list[str]]:
        """Each photo's side in a model (its _read_views), and the photos on side 1."""
        task = ctx.progress.task("choosing each photo's side of the look-alike scene", None)
        sides, _ = sides_of_views(*model_views, check.options, side_opts)
        task.done()
        return sides, sorted(n for n, s in sides.items() if s)

    mend = {"conflicts_before": len(check.conflicts), "rounds": []}
    current_db = db
    sides, moved = apart(views)
    for round_ in range(1, MEND_SIDES_ROUNDS + 1):
        if not moved:
            break
        across = pairs_across_sides(rec, current_db, sides, side_opts.explained_px)
        next_db = work / f"database_sides_{round_}.db"
        shutil.copy(current_db, next_db)
        drop_pairs(next_db, across)
        ctx.info(
            f"look-alike sides: {len(moved)} photos put on the other side ({', '.join(moved[:5])}{' ...' if len(moved) > 5 else ''}); "
            f"mapping again without the {len(across)} pairs that contradict the sides"
        )
        record = {"photos_moved": moved, "pairs_dropped": len(across), "registered": 0, "kept": False}
        mend["rounds"].append(record)
        try:
            retry = map_database(ctx, next_db, images, work / f"mapping_sides_{round_}", fixed_camera, num_photos)
        except InputError:  # nothing mapped without the dropped pairs
            break
        task = ctx.progress.task("final bundle adjustment of the mended model", None)
        retry_outcome = {}
        retry = refine(retry, opts, info=ctx.info, outcome=retry_outcome)
        task.done()
        retry_views = _read_views(ctx, retry, images)
        retry_check = _look_alike(ctx, retry_views)
        retry_sides, retry_moved = apart(retry_views)
        record.update(registered=retry.num_reg_images(), conflicts=len(retry_check.conflicts), photos_apart_after=len(retry_moved))
        record["kept"] = (
            retry.num_reg_images() >= rec.num_reg_images() and len(retry_check.conflicts) < len(check.conflicts) and len(retry_moved) < len(moved)
            and (not in_capture_order or len(_jumps(retry)) <= len(_jumps(rec)))
        )
        if not record["kept"]:
            break
        rec, check, outcome, current_db, sides, moved = retry, retry_check, retry_outcome, next_db, retry_sides, retry_moved
        if not check.conflicts:
            ctx.info(f"look-alike sides mended: the check finds no conflict in the model mapped again ({retry.num_reg_images()} photos registered)")
            break
    check.mend = mend
    return rec, check, outcome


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


def _read_views(ctx: StageContext, rec, images: Path) -> tuple[list[View], np.ndarray]:
    """rec's registered photos at the look-alike check's working size, and its points
    (look_alike.views_of_reconstruction): read once per model, for the check and, where it
    finds conflicts, the side comparison."""
    task = ctx.progress.task("reading the photos to compare nearby ones", None)
    views = views_of_reconstruction(rec, lambda name: images / name, LookAlikeOptions())
    task.done()
    return views


def _look_alike(ctx: StageContext, views: tuple[list[View], np.ndarray]) -> LookAlikeCheck:
    """Compare nearby photos where the model says they see the same surface (look_alike.py);
    `views` as _read_views gives them."""
    task = ctx.progress.task("checking nearby photos against each other", None)
    check = check_views(*views, LookAlikeOptions())
    task.done()
    return check


def _warn_look_alike(ctx: StageContext, check: LookAlikeCheck) -> None:
    """Warn, naming the pairs, where nearby photos disagree (a scene that looks alike from
    several sides, registered with photos on the wrong side)."""
    bad = check.conflicts
    if not bad:
        return
    pairs = ", ".join(f"{p.a} / {p.b} ({p.disagreement:.0%} of {p.points} points)" for p in bad[:5])
    tried = ""
    if check.mend is not None:
        tried = (
            " Putting photos on the other side and mapping again did not remove them." if check.mend["rounds"]
            else " Compared at every point they see, the photos all look to be on one side, so nothing was mapped again."
        )
    ctx.warn(
        f"{len(bad)} pairs of nearby photos look different where the model says they see the same surface: {pairs}"
        + (" ..." if len(bad) > 5 else "")
        + ". The scene probably looks alike from several sides (a box, a can, a symmetric building) and some photos"
        " are registered on the wrong side; the poses, and every method's views, are then wrong." + tried + " Photos that show"
        " what tells the sides apart (a label, the top, the surroundings) help; so does removing the photos named."
    )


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
        look_alike = _look_alike(ctx, _read_views(ctx, rec, manifest.images_dir))
    else:
        rec, matcher, adjustment, look_alike = _reconstruct(ctx, manifest, work)
    t_map = time.perf_counter() - t0
    names = [e.name for e in manifest.photos]
    registered, unregistered = _check_registered(ctx, names, rec)
    _warn_look_alike(ctx, look_alike)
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
    version="12",
    params=SfmParams,
    needs=("ingest",),
    run=run,
    summary="pycolmap features, matching and mapping; undistorted PINHOLE model and scene frame",
    exports=(("sparse", "sparse"), ("transforms.json", "transforms.json")),
    isolated=True,
    space=space_needed,
)
