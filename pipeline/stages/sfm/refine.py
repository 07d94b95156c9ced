"""The final bundle adjustment of the sfm stage: a robust loss, the focal length held at
its EXIF value where the photos do not determine it, then the principal point.

COLMAP's global bundle adjustment minimizes plain squared reprojection error. Its
residuals are heavy-tailed (on the sample capture the median is 0.1 px while 2 % exceed
2 px: features on occlusion edges and slightly wrong matches that pass the mapper's 4 px
filter), and that tail, not the keypoint noise, sets the pose error. One more bundle
adjustment under a Cauchy loss (scale 1 px) discounts it (BENCHMARKS.md, SfM).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ...io.colmap import set_option
from ...io.glog import info_dropped

LOSSES = ("cauchy", "soft_l1", "huber", "trivial")

# The refined principal point is kept when its shift from the image centre is this many
# standard deviations squared (Mahalanobis, 2 dof) from zero: 7 sigma. BA covariances are
# optimistic, so the bar is high: it lies between the spurious shifts of captures whose true
# point is the centre and a real offset (DESIGN-NOTES.md, "SfM principal point").
PP_MIN_MAHALANOBIS2 = 49.0

# A focal length whose standard deviation after bundle adjustment exceeds this share of
# it is not determined by the photos (a forward-facing capture: a small baseline and one
# direction trade focal length against depth). Where EXIF gave one, it is used instead.
FOCAL_MAX_REL_SIGMA = 0.01

# Where an observation's point is seen, on average over the observations, in more photos than
# this, the final adjustment solves its reduced camera system iteratively (Ceres'
# ITERATIVE_SCHUR, Schur-Jacobi preconditioner) instead of factorizing it (SPARSE_SCHUR,
# COLMAP's choice up to 1000 photos). Forming the system costs the sum over the points of
# their track length squared, the iterative solve a multiple of the observations: the
# factorization wins on short tracks (a video), the iterative solve on long ones (hundreds of
# photos of one room), both reaching the same optimum (BENCHMARKS.md, "SfM at scale").
ITERATIVE_MIN_TRACK_LENGTH = 30.0


@dataclass(frozen=True)
class RefineOptions:
    """
    loss: robust loss of the final bundle adjustment (LOSSES); "trivial" is plain least squares.
    loss_scale: residual in pixels where the loss starts to discount.
    refine_intrinsics: focal length and distortion free (False when the user gave the camera).
    principal_point: "auto" (refine, keep only when well determined), "on", "off".
    focal_priors: {camera_id: focal length in pixels} from EXIF; a camera whose refined focal
        length the photos do not determine (FOCAL_MAX_REL_SIGMA) is held at its prior.
    solver_settings: ((attribute path, value), ...) set on every adjustment's
        pycolmap.BundleAdjustmentOptions after the rest, e.g.
        ("ceres.solver_options.max_num_iterations", 50) (benchmarks compare solver options).
    """

    loss: str = "cauchy"
    loss_scale: float = 1.0
    refine_intrinsics: bool = True
    principal_point: str = "auto"
    focal_priors: dict | None = None
    solver_settings: tuple = ()


def observed_track_length(rec) -> float:
    """The track length of an observation's point, averaged over the observations of `rec`:
    sum(L^2) / sum(L) over its points' track lengths L (0 without points)."""
    lengths = np.array([p.track.length() for p in rec.points3D.values()], dtype=float)
    return float((lengths**2).sum() / lengths.sum()) if lengths.size else 0.0


def ba_options(opts: RefineOptions, refine_pp: bool, refine_focal: bool = True, iterative: bool = False):
    """pycolmap.BundleAdjustmentOptions of the final adjustment under `opts`; `iterative`:
    the linear solver ITERATIVE_SCHUR (else pycolmap's choice by the number of photos)."""
    import pycolmap
    from pycolmap.pyceres import LinearSolverType, PreconditionerType

    ba = pycolmap.BundleAdjustmentOptions()
    ba.print_summary = False
    ba.refine_focal_length = opts.refine_intrinsics and refine_focal
    ba.refine_extra_params = opts.refine_intrinsics
    ba.refine_principal_point = refine_pp
    ba.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, opts.loss.upper())
    ba.ceres.loss_function_scale = opts.loss_scale
    # pycolmap's default (function tolerance 0) runs a robust problem to 100 iterations;
    # 1e-6 stops at the same poses, sooner.
    ba.ceres.solver_options.function_tolerance = 1e-6
    if iterative:
        ba.ceres.auto_select_solver_type = False
        ba.ceres.solver_options.linear_solver_type = LinearSolverType.ITERATIVE_SCHUR
        ba.ceres.solver_options.preconditioner_type = PreconditionerType.SCHUR_JACOBI
    for path, value in opts.solver_settings:
        set_option(ba, path, value)
    return ba


def bundle_adjust(rec, ba) -> None:
    """pycolmap.bundle_adjustment of `rec` under `ba`, its glog INFO lines dropped."""
    import pycolmap

    with info_dropped():
        pycolmap.bundle_adjustment(rec, ba)


def whole_model_config(rec):
    """pycolmap.BundleAdjustmentConfig over every posed image of `rec`, the gauge fixed by
    two cameras' poses."""
    import pycolmap

    config = pycolmap.BundleAdjustmentConfig()
    for image_id, image in rec.images.items():
        if image.has_pose:
            config.add_image(image_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    return config


def _intrinsics_covariance(rec, ba):
    """pycolmap's BA covariance estimate of `rec` under `ba` with the gauge fixed, and the
    scale (mean reprojection error squared) it takes; (None, 0) where it fails."""
    import pycolmap

    # the intrinsics' covariance does not depend on the gauge, but the estimate needs one
    # fixed: without it a reconstruction can come out rank-deficient by one
    config = whole_model_config(rec)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(ba, config, rec)
    cov = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), rec, adjuster)
    return cov, rec.compute_mean_reprojection_error() ** 2


def principal_point_covariance(rec, ba) -> dict | None:
    """{camera_id: (2, 2) covariance of the principal point in px^2}, scaled by the mean
    reprojection error squared; None where pycolmap cannot estimate it."""
    cov, sigma2 = _intrinsics_covariance(rec, ba)
    if cov is None:
        return None
    out = {}
    for cid, cam in rec.cameras.items():
        c = cov.get_other_params_cov(cam.params)
        idx = list(cam.principal_point_idxs())
        if c is None or c.shape[0] < max(idx) + 1:
            return None
        out[cid] = c[np.ix_(idx, idx)] * sigma2
    return out


def focal_sigmas(rec, ba) -> dict:
    """{camera_id: standard deviation of the focal length in px} where pycolmap can
    estimate it (the first focal parameter)."""
    cov, sigma2 = _intrinsics_covariance(rec, ba)
    if cov is None:
        return {}
    out = {}
    for cid, cam in rec.cameras.items():
        c = cov.get_other_params_cov(cam.params)
        i = list(cam.focal_length_idxs())[0]
        if c is not None and c.shape[0] > i:
            out[cid] = float(np.sqrt(max(c[i, i], 0.0) * sigma2))
    return out


def hold_undetermined_focals(rec, opts: RefineOptions, info) -> list[int]:
    """Where a camera with an EXIF focal length came out of bundle adjustment with a focal
    length the photos do not determine, put the EXIF value back. Returns those cameras' ids."""
    if not opts.focal_priors:
        return []
    sigmas = focal_sigmas(rec, ba_options(opts, refine_pp=False))
    held = []
    for cid, prior in opts.focal_priors.items():
        if cid not in rec.cameras or cid not in sigmas:
            continue
        cam = rec.cameras[cid]
        f = float(cam.params[list(cam.focal_length_idxs())[0]])
        if sigmas[cid] > FOCAL_MAX_REL_SIGMA * f:
            held.append((cid, f, sigmas[cid], prior))
            params = list(cam.params)
            for i in cam.focal_length_idxs():
                params[i] = prior
            cam.params = params
    for cid, f, sigma, prior in held:
        info(f"camera {cid}: the photos do not determine the focal length ({f:.0f} +- {sigma:.0f} px, a forward-facing "
             f"capture?); held at the EXIF value {prior:.0f} px")
    return [int(cid) for cid, *_ in held]


def refine(rec, opts: RefineOptions, info=lambda msg: None, outcome: dict | None = None):
    """Bundle-adjust `rec` (pycolmap.Reconstruction) under `opts.loss`; then, unless the
    intrinsics are fixed or `principal_point` is "off", once more with the principal point
    free, kept per `principal_point`. Returns the reconstruction to use (`rec` is changed).
    `outcome`, where given, receives what was decided: "focal_held" (camera ids held at their
    EXIF focal length), "principal_point" ("centre", "refined", or "given" with the
    intrinsics fixed) and, where judged, "principal_point_sigma" (the smallest offset from
    the centre over the cameras, in standard deviations), and "seconds" (wall seconds of its
    steps: the robust adjustment, the focal check, the principal point's adjustment and its
    covariance), "observed_track_length" and "linear_solver" ("iterative" or "direct")."""
    import pycolmap

    outcome = {} if outcome is None else outcome
    seconds = outcome["seconds"] = {}
    t = time.perf_counter()

    def lap(step: str) -> None:
        nonlocal t
        now = time.perf_counter()
        seconds[step] = round(seconds.get(step, 0.0) + now - t, 3)
        t = now

    track_length = observed_track_length(rec)
    outcome["observed_track_length"] = round(track_length, 1)
    iterative = track_length > ITERATIVE_MIN_TRACK_LENGTH
    outcome["linear_solver"] = "iterative" if iterative else "direct"
    bundle_adjust(rec, ba_options(opts, refine_pp=False, iterative=iterative))
    lap("robust_adjustment")
    held = hold_undetermined_focals(rec, opts, info) if opts.refine_intrinsics else []
    lap("focal_check")
    outcome["focal_held"] = held
    if held:
        bundle_adjust(rec, ba_options(opts, refine_pp=False, refine_focal=False, iterative=iterative))
        lap("robust_adjustment")
    if not opts.refine_intrinsics:
        outcome["principal_point"] = "given"
        return rec
    outcome["principal_point"] = "centre"
    if opts.principal_point == "off":
        return rec
    with_pp = pycolmap.Reconstruction(rec)
    ba = ba_options(opts, refine_pp=True, refine_focal=not held, iterative=iterative)
    bundle_adjust(with_pp, ba)
    lap("principal_point_adjustment")
    if opts.principal_point == "on":
        info("principal point refined")
        outcome["principal_point"] = "refined"
        return with_pp
    covs = principal_point_covariance(with_pp, ba)
    lap("principal_point_covariance")
    if covs is None:
        info("principal point kept at the image centre (its uncertainty could not be estimated)")
        return rec
    scores = []
    for cid, cam in with_pp.cameras.items():
        d = np.array([cam.principal_point_x - cam.width / 2, cam.principal_point_y - cam.height / 2])
        scores.append(float(d @ np.linalg.solve(covs[cid], d)))
    sigma = float(np.sqrt(min(scores)))
    outcome["principal_point_sigma"] = round(sigma, 2)
    if min(scores) >= PP_MIN_MAHALANOBIS2:
        info(f"principal point refined (offset from the centre at {sigma:.1f} sigma)")
        outcome["principal_point"] = "refined"
        return with_pp
    info(f"principal point kept at the image centre (estimated offset only {sigma:.1f} sigma)")
    return rec
