"""The final bundle adjustment of the sfm stage: a robust loss, then the principal point.

COLMAP's global bundle adjustment minimizes plain squared reprojection error. Its
residuals are heavy-tailed (on the sample capture the median is 0.1 px while 2 % exceed
2 px: features on occlusion edges and slightly wrong matches that pass the mapper's 4 px
filter), and that tail, not the keypoint noise, sets the pose error. One more bundle
adjustment under a Cauchy loss (scale 1 px) discounts it (BENCHMARKS.md, SfM).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

LOSSES = ("cauchy", "soft_l1", "huber", "trivial")

# The refined principal point is kept when its shift from the image centre is this many
# standard deviations squared (Mahalanobis, 2 dof) from zero. BA covariances are
# optimistic, so the bar is high: it lies between the spurious shift of captures whose true
# point is the centre and a real offset (DESIGN-NOTES.md, "SfM principal point").
PP_MIN_MAHALANOBIS2 = 25.0


@dataclass(frozen=True)
class RefineOptions:
    """
    loss: robust loss of the final bundle adjustment (LOSSES); "trivial" is plain least squares.
    loss_scale: residual in pixels where the loss starts to discount.
    refine_intrinsics: focal length and distortion free (False when the user gave the camera).
    principal_point: "auto" (refine, keep only when well determined), "on", "off".
    """

    loss: str = "cauchy"
    loss_scale: float = 1.0
    refine_intrinsics: bool = True
    principal_point: str = "auto"


def ba_options(opts: RefineOptions, refine_pp: bool):
    """pycolmap.BundleAdjustmentOptions of the final adjustment under `opts`."""
    import pycolmap

    ba = pycolmap.BundleAdjustmentOptions()
    ba.print_summary = False
    ba.refine_focal_length = opts.refine_intrinsics
    ba.refine_extra_params = opts.refine_intrinsics
    ba.refine_principal_point = refine_pp
    ba.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, opts.loss.upper())
    ba.ceres.loss_function_scale = opts.loss_scale
    # pycolmap's default (function tolerance 0) runs a robust problem to 100 iterations;
    # 1e-6 stops at the same poses, sooner.
    ba.ceres.solver_options.function_tolerance = 1e-6
    return ba


def principal_point_covariance(rec, ba) -> dict | None:
    """{camera_id: (2, 2) covariance of the principal point in px^2}, scaled by the mean
    reprojection error squared; None where pycolmap cannot estimate it."""
    import pycolmap

    config = pycolmap.BundleAdjustmentConfig()
    for image_id, image in rec.images.items():
        if image.has_pose:
            config.add_image(image_id)
    # the principal point's covariance does not depend on the gauge, but the estimate needs
    # one fixed: without it a reconstruction can come out rank-deficient by one
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(ba, config, rec)
    cov = pycolmap.estimate_ba_covariance(pycolmap.BACovarianceOptions(), rec, adjuster)
    if cov is None:
        return None
    sigma2 = rec.compute_mean_reprojection_error() ** 2
    out = {}
    for cid, cam in rec.cameras.items():
        c = cov.get_other_params_cov(cam.params)
        idx = list(cam.principal_point_idxs())
        if c is None or c.shape[0] < max(idx) + 1:
            return None
        out[cid] = c[np.ix_(idx, idx)] * sigma2
    return out


def refine(rec, opts: RefineOptions, info=lambda msg: None):
    """Bundle-adjust `rec` (pycolmap.Reconstruction) under `opts.loss`; then, unless the
    intrinsics are fixed or `principal_point` is "off", once more with the principal point
    free, kept per `principal_point`. Returns the reconstruction to use (`rec` is changed)."""
    import pycolmap

    pycolmap.bundle_adjustment(rec, ba_options(opts, refine_pp=False))
    if not opts.refine_intrinsics or opts.principal_point == "off":
        return rec
    with_pp = pycolmap.Reconstruction(rec)
    ba = ba_options(opts, refine_pp=True)
    pycolmap.bundle_adjustment(with_pp, ba)
    if opts.principal_point == "on":
        info("principal point refined")
        return with_pp
    covs = principal_point_covariance(with_pp, ba)
    if covs is None:
        info("principal point kept at the image centre (its uncertainty could not be estimated)")
        return rec
    scores = []
    for cid, cam in with_pp.cameras.items():
        d = np.array([cam.principal_point_x - cam.width / 2, cam.principal_point_y - cam.height / 2])
        scores.append(float(d @ np.linalg.solve(covs[cid], d)))
    if min(scores) >= PP_MIN_MAHALANOBIS2:
        info(f"principal point refined (offset from the centre at {np.sqrt(min(scores)):.1f} sigma)")
        return with_pp
    info(f"principal point kept at the image centre (estimated offset only {np.sqrt(min(scores)):.1f} sigma)")
    return rec
