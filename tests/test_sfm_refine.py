"""The sfm stage's final bundle adjustment (pipeline/sfm_refine.py) on synthetic
reconstructions whose truth is known: the robust loss against outlying observations, and
the principal-point decision."""

import numpy as np
import pytest

from pipeline.geometry.camera import Camera, cameras_from_reconstruction, intrinsics, look_at
from pipeline.eval.poses import pose_errors
from pipeline.stages.sfm.refine import RefineOptions, refine

W, H, F = 640, 480, 500.0


def _truth(pp_offset=(0.0, 0.0), n_cams=10, n_points=500, seed=0):
    """Cameras on a wavy arc at 4 m looking at a 2 m box of points; {name: Camera}, points (N, 3)."""
    rng = np.random.default_rng(seed)
    K = intrinsics(F, F, W / 2 + pp_offset[0], H / 2 + pp_offset[1])
    points = rng.uniform(-1.0, 1.0, (n_points, 3))
    cams = {}
    for i, a in enumerate(np.linspace(-0.6, 0.6, n_cams)):
        eye = np.array([4.0 * np.sin(a), -4.0 * np.cos(a), 1.5 * np.sin(2.5 * a)])
        R = look_at(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        cams[f"{i:02d}.png"] = Camera(K, R, -R @ eye, W, H, f"{i:02d}.png")
    return cams, points


def _reconstruction(cams, points, noise_px, outlier_fraction, seed=1, track_length=None):
    """A pycolmap Reconstruction (SIMPLE_RADIAL, principal point at the image centre) of
    `cams`/`points`, observed with Gaussian noise and a fraction of 1.5-3.5 px outliers
    (the size that passes the mapper's 4 px filter), started from slightly wrong poses.
    Each point is observed in every image, or in `track_length` consecutive ones."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_RADIAL", width=W, height=H, params=[F, W / 2, H / 2, 0.0], camera_id=1))
    obs = []
    for image_id, (name, cam) in enumerate(sorted(cams.items()), start=1):
        uv, z = cam.project(points)
        uv = uv + rng.normal(0.0, noise_px, uv.shape)
        bad = rng.random(len(uv)) < outlier_fraction
        angle = rng.uniform(0, 2 * np.pi, bad.sum())
        uv[bad] += rng.uniform(1.5, 3.5, bad.sum())[:, None] * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        image.points2D = pycolmap.Point2DList([pycolmap.Point2D(p) for p in uv])
        dR = Rotation.from_rotvec(rng.normal(0, np.radians(0.2), 3)).as_matrix()
        start = pycolmap.Rigid3d(pycolmap.Rotation3d(dR @ cam.R), cam.t + rng.normal(0, 0.01, 3))
        rec.add_image_with_trivial_frame(image, start)
        obs.append(image_id)
    for k, X in enumerate(points):
        pid = rec.add_point3D(X + rng.normal(0, 0.01, 3), pycolmap.Track())
        start = k % (len(obs) - track_length + 1) if track_length else 0
        for image_id in obs[start:start + track_length] if track_length else obs:
            rec.add_observation(pid, pycolmap.TrackElement(image_id, k))
    return rec


def _errors(rec, cams):
    return pose_errors(cameras_from_reconstruction(rec), cams)


def test_cauchy_loss_discounts_outlying_observations():
    cams, points = _truth()
    plain = refine(_reconstruction(cams, points, 0.1, 0.05), RefineOptions(loss="trivial", principal_point="off"))
    robust = refine(_reconstruction(cams, points, 0.1, 0.05), RefineOptions(loss="cauchy", principal_point="off"))
    e_plain, e_robust = _errors(plain, cams), _errors(robust, cams)
    assert e_plain["registered"] == e_robust["registered"] == 10
    # same observations, same start: only the loss differs
    assert e_robust["median_rotation_deg"] < 0.6 * e_plain["median_rotation_deg"]
    assert e_robust["median_center_error_rel"] < 0.6 * e_plain["median_center_error_rel"]


def test_without_outliers_the_losses_agree():
    cams, points = _truth()
    plain = _errors(refine(_reconstruction(cams, points, 0.1, 0.0), RefineOptions(loss="trivial", principal_point="off")), cams)
    robust = _errors(refine(_reconstruction(cams, points, 0.1, 0.0), RefineOptions(loss="cauchy", principal_point="off")), cams)
    assert robust["median_rotation_deg"] < 0.01
    assert abs(robust["median_rotation_deg"] - plain["median_rotation_deg"]) < 0.003


@pytest.mark.parametrize("offset", [(0.0, 0.0), (10.0, -8.0)])
def test_principal_point_is_kept_only_when_well_determined(offset):
    cams, points = _truth(pp_offset=offset)
    messages, outcome = [], {}
    rec = refine(_reconstruction(cams, points, 0.2, 0.02), RefineOptions(), info=messages.append, outcome=outcome)
    cam = next(iter(rec.cameras.values()))
    if offset == (0.0, 0.0):
        assert (cam.principal_point_x, cam.principal_point_y) == (W / 2, H / 2)
        assert "kept at the image centre" in messages[-1]
        assert outcome["principal_point"] == "centre" and outcome["principal_point_sigma"] < 7
    else:
        assert abs(cam.principal_point_x - (W / 2 + offset[0])) < 1.0
        assert abs(cam.principal_point_y - (H / 2 + offset[1])) < 1.0
        assert "principal point refined" in messages[-1]
        assert outcome["principal_point"] == "refined" and outcome["principal_point_sigma"] >= 7


def test_fixed_intrinsics_stay_fixed():
    cams, points = _truth(pp_offset=(7.0, -5.0))
    outcome = {}
    rec = refine(_reconstruction(cams, points, 0.1, 0.02), RefineOptions(refine_intrinsics=False), outcome=outcome)
    assert list(next(iter(rec.cameras.values())).params) == [F, W / 2, H / 2, 0.0]
    seconds = outcome.pop("seconds")
    assert outcome == {"focal_held": [], "principal_point": "given", "observed_track_length": 10.0, "linear_solver": "direct"}
    assert set(seconds) == {"robust_adjustment", "focal_check"} and all(s >= 0 for s in seconds.values())


def _linear_solver(rec, ba):
    """The linear solver Ceres used adjusting a copy of all of `rec` under `ba`."""
    import pycolmap

    from pipeline.stages.sfm.refine import whole_model_config

    rec = pycolmap.Reconstruction(rec)
    adjuster = pycolmap.create_default_ceres_bundle_adjuster(ba, whole_model_config(rec), rec)
    return adjuster.solve().ceres_summary.linear_solver_type_used


def test_long_tracks_are_adjusted_iteratively_to_the_same_poses(monkeypatch):
    from pycolmap.pyceres import LinearSolverType as solvers

    from pipeline.stages.sfm import refine as refine_module
    from pipeline.stages.sfm.refine import ITERATIVE_MIN_TRACK_LENGTH, observed_track_length

    n = 60  # more photos than pycolmap solves densely (50), so its own choice is SPARSE_SCHUR
    assert 20 < ITERATIVE_MIN_TRACK_LENGTH < n
    cams, points = _truth(n_cams=n, n_points=150)
    short = _reconstruction(cams, points, 0.1, 0.02, track_length=20)
    assert observed_track_length(short) == pytest.approx(20.0)
    outcome = {}
    refine(short, RefineOptions(principal_point="off"), outcome=outcome)
    assert outcome["linear_solver"] == "direct"

    full = _reconstruction(cams, points, 0.1, 0.02)  # every point in every photo
    assert observed_track_length(full) == pytest.approx(n)
    iterative = refine(full, RefineOptions(principal_point="off"), outcome=outcome)
    assert outcome["linear_solver"] == "iterative"
    iterative = _errors(iterative, cams)
    assert _linear_solver(full, refine_module.ba_options(RefineOptions(), False, iterative=True)) == solvers.ITERATIVE_SCHUR
    assert _linear_solver(full, refine_module.ba_options(RefineOptions(), False)) == solvers.SPARSE_SCHUR
    monkeypatch.setattr(refine_module, "ITERATIVE_MIN_TRACK_LENGTH", 1e9)
    factorized = _errors(refine(_reconstruction(cams, points, 0.1, 0.02), RefineOptions(principal_point="off")), cams)
    assert iterative["registered"] == factorized["registered"] == n
    assert iterative["median_rotation_deg"] == pytest.approx(factorized["median_rotation_deg"], rel=0.01)


def test_solver_settings_reach_every_adjustment_and_unknown_names_fail():
    from pipeline.stages.sfm.refine import ba_options

    opts = RefineOptions(solver_settings=(("ceres.solver_options.max_num_iterations", 7), ("ceres.loss_function_scale", 2.5)))
    for pp, focal, iterative in ((False, True, False), (True, False, True)):
        ba = ba_options(opts, pp, focal, iterative)
        assert ba.ceres.solver_options.max_num_iterations == 7
        assert ba.ceres.loss_function_scale == 2.5
    assert ba_options(RefineOptions(), False).ceres.solver_options.max_num_iterations != 7
    with pytest.raises(AttributeError):
        ba_options(RefineOptions(solver_settings=(("ceres.solver_options.max_iterations", 7),)), False)


def test_relative_rotation_error_needs_no_alignment():
    cams, _ = _truth()
    # the truth seen in another similarity frame: rotated, scaled, moved
    from scipy.spatial.transform import Rotation

    S = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    moved = [Camera(c.K, c.R @ S.T, 2.5 * c.t - c.R @ S.T @ np.array([1.0, 2.0, 3.0]) * 2.5, W, H, c.name) for c in cams.values()]
    e = pose_errors(moved, cams)
    assert e["median_relative_rotation_deg"] < 1e-6 and e["median_rotation_deg"] < 1e-6
    # one camera turned by 0.5 deg: 9 of its 45 pairs are off by 0.5 deg, the median pair is not
    tilted = list(moved)
    c = tilted[3]
    R = Rotation.from_rotvec([0, np.radians(0.5), 0]).as_matrix() @ c.R
    tilted[3] = Camera(c.K, R, -R @ c.center, W, H, c.name)
    e = pose_errors(tilted, cams)
    assert e["median_relative_rotation_deg"] < 1e-6
    assert e["max_rotation_deg"] == pytest.approx(0.5, abs=0.05)


def _forward_truth(n_points=600, seed=0):
    """A forward-facing capture: a 3 x 3 grid of cameras 0.4 m wide, all looking along +y
    at points 3-5 m away. {name: Camera}, points (N, 3)."""
    rng = np.random.default_rng(seed)
    K = intrinsics(F, F, W / 2, H / 2)
    points = np.c_[rng.uniform(-1.5, 1.5, n_points), rng.uniform(3.0, 5.0, n_points), rng.uniform(-1.1, 1.1, n_points)]
    cams = {}
    for i, (x, z) in enumerate([(x, z) for x in (-0.2, 0.0, 0.2) for z in (-0.15, 0.0, 0.15)]):
        eye = np.array([x, 0.0, z])
        R = look_at(eye, eye + np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0]))
        cams[f"{i:02d}.png"] = Camera(K, R, -R @ eye, W, H, f"{i:02d}.png")
    return cams, points


def _set_focal(rec, f):
    cam = rec.cameras[1]
    params = list(cam.params)
    params[0] = f
    cam.params = params


def test_focal_length_the_photos_do_not_determine_is_held_at_exif():
    """Forward-facing cameras trade focal length against depth: the BA's focal length is
    uncertain by more than 1 %, so the EXIF value (0.5 % off the truth) replaces the
    mapper's (10 % off). (Its effect on the poses of the forward-facing sample capture
    is in BENCHMARKS.md, SfM.)"""
    cams, points = _forward_truth()
    messages = []
    rec = _reconstruction(cams, points, 0.2, 0.0)
    _set_focal(rec, 0.9 * F)
    rec = refine(rec, RefineOptions(principal_point="off", focal_priors={1: 1.005 * F}), info=messages.append)
    assert rec.cameras[1].params[0] == pytest.approx(1.005 * F)
    assert any("do not determine the focal length" in m and "EXIF" in m for m in messages)
    assert _errors(rec, cams)["median_rotation_deg"] < 0.2


def test_focal_length_the_photos_determine_is_refined_over_a_wrong_exif():
    """On the arc the focal length is well determined: a wrong EXIF prior (10 % off) is
    not held, the BA finds the true focal length."""
    cams, points = _truth()
    messages = []
    rec = refine(_reconstruction(cams, points, 0.2, 0.0), RefineOptions(principal_point="off", focal_priors={1: 1.1 * F}),
                 info=messages.append)
    assert rec.cameras[1].params[0] == pytest.approx(F, rel=0.002)
    assert not any("do not determine" in m for m in messages)


def test_glog_info_lines_are_dropped_and_the_rest_passes(capfd):
    import os

    from pipeline.io.glog import info_dropped

    with info_dropped():
        os.write(2, b"I20261217 10:13:51.298258 140043169287040 bundle_adjustment.cc:46] === Global bundle adjustment ===\n")
        os.write(2, b"W20261217 10:13:51.301000 140043169287040 reconstruction.cc:12] something to know\n")
        os.write(2, b"plain text from C++\n")
    err = capfd.readouterr().err
    assert "Global bundle adjustment" not in err
    assert "something to know" in err and "plain text from C++" in err


def test_refine_prints_no_glog_info(capfd):
    cams, points = _truth()
    refine(_reconstruction(cams, points, 0.2, 0.02), RefineOptions())
    err = capfd.readouterr().err
    assert "bundle_adjustment.cc" not in err and "timer.cc" not in err


def test_incremental_mapping_options_follow_the_parameters():
    """The mapper's global adjustments at sfm.global_ba_ratio, in sfm.global_ba_refinements
    rounds, over the points that add coverage; a given camera stays fixed through mapping."""
    from pipeline.core.params import ParamError
    from pipeline.stages.sfm.mapping import incremental_options
    from pipeline.stages.sfm.params import SfmParams

    opts = incremental_options(SfmParams(global_ba_ratio=1.25, global_ba_refinements=3, seed=3), fixed_camera=False)
    assert opts.ba_global_frames_ratio == pytest.approx(1.25) and opts.ba_global_points_ratio == pytest.approx(1.25)
    assert opts.ba_global_max_refinements == 3 and incremental_options(SfmParams(), False).ba_global_max_refinements == 1
    assert opts.mapper.ba_global_ignore_redundant_points3D and opts.random_seed == 3
    assert opts.ba_refine_focal_length and opts.mapper.abs_pose_refine_focal_length
    fixed = incremental_options(SfmParams(), fixed_camera=True)
    assert not (fixed.ba_refine_focal_length or fixed.ba_refine_extra_params or fixed.mapper.abs_pose_refine_focal_length)
    with pytest.raises(ParamError):
        SfmParams(global_ba_ratio=1.0)
    with pytest.raises(ParamError):
        SfmParams(global_ba_refinements=0)
