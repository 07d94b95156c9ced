"""How well can poses be scored on a capture? Alignment conditioning and a noise floor.

    .venv/bin/python benchmarks/sfm_floor.py WORKDIR GT.json [--trials 8] [--out FILE.json]

WORKDIR holds an `ibr run --until sfm` of the capture whose ground truth is GT.json (run
with the true K fixed, `--intrinsics ... --camera-model PINHOLE`, for the floor to mean
what it says). Five things:

1. The pose errors of that run (`ibr eval-poses`), with the alignment-free relative
   rotation error beside the Sim3-aligned one.
2. Alignment conditioning: the rotation between the Sim3 fitted to the camera centres
   (what eval-poses uses) and the rotation that best aligns the orientations, expressed
   on the principal axes of the true centres, with the spread of the centres along each.
3. A noise floor: the true poses and K, the run's tracks triangulated from them, every
   observation replaced by its exact projection plus Gaussian noise with the run's own
   robust residual spread (1.4826 x MAD per axis), bundle-adjusted from the truth with K
   fixed, then scored like the run. What a perfect pipeline with outlier-free keypoints
   of that accuracy would measure, over --trials noise draws.
4. Implied intrinsics: the run's tracks adjusted with the true poses held fixed, the
   principal point (and focal lengths) free: the K the keypoints imply for the true
   poses, and how well the true poses fit the keypoints next to the run's own poses.
5. Principal-point sensitivity: the run re-adjusted with the given principal point moved
   by a fraction of a pixel, scored again: how much the figure depends on the given K.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.geometry.camera import cameras_from_reconstruction  # noqa: E402
from pipeline.eval.poses import load_gt_cameras, match_names, pose_errors  # noqa: E402
from pipeline.geometry.transforms import rotation_angle_deg  # noqa: E402
from pipeline.stages.sfm.refine import RefineOptions, ba_options  # noqa: E402


def _model(workdir: Path):
    import pycolmap

    doc = json.loads((workdir / "out" / "run.json").read_text())
    key = next(s["key"] for s in doc["stages"] if s["stage"] == "sfm")
    rec = pycolmap.Reconstruction()
    rec.read(str(workdir / "cache" / "sfm" / key / "sparse" / "0"))
    return rec


def residuals(rec) -> np.ndarray:
    """(M, 2) reprojection residuals in pixels of every observation."""
    out = []
    for image in rec.images.values():
        cam, T = rec.cameras[image.camera_id], image.cam_from_world().matrix()
        for p in image.points2D:
            if p.has_point3D():
                uv = cam.img_from_cam(T[:, :3] @ rec.points3D[p.point3D_id].xyz + T[:, 3])
                if uv is not None:  # None: behind the camera (a track triangulated from the truth can be)
                    out.append(uv - p.xy)
    return np.array(out)


def alignment_conditioning(rec, truth) -> dict:
    from scipy.spatial.transform import Rotation

    pairs = match_names(cameras_from_reconstruction(rec), truth)
    e = pose_errors([p[0] for p in pairs], truth)
    R_centres = np.array(e["sim3"]["R"])
    U, _, Vt = np.linalg.svd(sum(est.R.T @ gt.R for est, gt in pairs))
    R_orient = (U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt).T
    C = np.array([gt.center for _, gt in pairs])
    _, s, axes = np.linalg.svd(C - C.mean(axis=0))
    diff = Rotation.from_matrix(R_centres @ R_orient.T).as_rotvec()
    return {
        "centre_spread_m_per_axis": (s / np.sqrt(len(C))).tolist(),
        "centre_vs_orientation_alignment_deg_per_axis": np.degrees(axes @ diff).tolist(),
        "rotation_error_orientation_aligned_median_deg": float(np.median([rotation_angle_deg(gt.R, est.R @ R_orient.T) for est, gt in pairs])),
    }


def true_pose_model(rec, truth):
    """A copy of `rec` with the true poses and K (PINHOLE) and every track triangulated
    from the true cameras with its observed keypoints."""
    import pycolmap

    by_stem = {Path(n).stem: c for n, c in truth.items()}
    base = pycolmap.Reconstruction(rec)
    K = next(iter(truth.values())).K
    for cid, cam in base.cameras.items():
        cam.model = pycolmap.CameraModelId.PINHOLE
        cam.params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        base.cameras[cid] = cam
    for fid, frame in base.frames.items():
        image = next(im for im in base.images.values() if im.frame_id == fid)
        gt = by_stem[Path(image.name).stem]
        frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(gt.R), gt.t)
        base.frames[fid] = frame
    K_inv = np.linalg.inv(K)
    for pid, p in base.points3D.items():  # each track triangulated from the true cameras
        images = [base.images[el.image_id] for el in p.track.elements]
        uv1 = np.array([[*im.points2D[el.point2D_idx].xy, 1.0] for im, el in zip(images, p.track.elements)])
        X = pycolmap.triangulate_multi_view_point([im.cam_from_world().matrix() for im in images], uv1 @ K_inv.T)
        if X is not None:
            p.xyz = np.ravel(X)
            base.points3D[pid] = p
    return base


def _robust_ba_options(refine_focal: bool, refine_pp: bool):
    """The sfm stage's final adjustment (pipeline.stages.sfm.refine: Cauchy, 1 px), focal length
    and principal point free as asked, run to a tighter tolerance."""
    ba = ba_options(RefineOptions(refine_intrinsics=refine_focal), refine_pp)
    ba.ceres.solver_options.function_tolerance = 1e-10
    return ba


def _median_residual(rec) -> float:
    return float(np.median(np.linalg.norm(residuals(rec), axis=1)))


def implied_intrinsics(rec, truth) -> dict:
    """What the run's keypoints say about the given K and the true poses: the tracks
    adjusted with the true poses held fixed, (a) with the true K, (b) the principal point
    free, (c) focal lengths and principal point free; with the median residual of each
    beside the run's own (its poses adjusted to the keypoints)."""
    import pycolmap

    def adjust(refine_focal, refine_pp):
        r = true_pose_model(rec, truth)
        config = pycolmap.BundleAdjustmentConfig()
        for image_id in r.images:
            config.add_image(image_id)
        for frame_id in r.frames:
            config.set_constant_rig_from_world_pose(frame_id)
        pycolmap.create_default_ceres_bundle_adjuster(_robust_ba_options(refine_focal, refine_pp), config, r).solve()
        return r

    out = {"run": {"params": list(next(iter(rec.cameras.values())).params), "median_residual_px": _median_residual(rec)}}
    for name, flags in (("true_poses_true_K", (False, False)), ("true_poses_pp_free", (False, True)), ("true_poses_f_pp_free", (True, True))):
        r = adjust(*flags)
        out[name] = {"params": list(next(iter(r.cameras.values())).params), "median_residual_px": _median_residual(r)}
    return out


def principal_point_sensitivity(rec, truth, shifts_px) -> list[dict]:
    """The run re-adjusted (Cauchy, K fixed) with the given principal point moved by each
    (dcx, dcy) in pixels, and scored: how much the metric depends on the given K."""
    import pycolmap

    K = next(iter(truth.values())).K
    out = []
    for dcx, dcy in shifts_px:
        r = pycolmap.Reconstruction(rec)
        for cid, cam in r.cameras.items():
            cam.params = [K[0, 0], K[1, 1], K[0, 2] + dcx, K[1, 2] + dcy]
            r.cameras[cid] = cam
        pycolmap.bundle_adjustment(r, _robust_ba_options(False, False))
        e = pose_errors(cameras_from_reconstruction(r), truth)
        out.append({"dcx_px": dcx, "dcy_px": dcy, "median_rotation_deg": e["median_rotation_deg"], "median_relative_rotation_deg": e["median_relative_rotation_deg"]})
    return out


def noise_floor(rec, truth, sigma_px: float, trials: int, seed: int = 0) -> list[float]:
    import pycolmap

    K = next(iter(truth.values())).K
    base = true_pose_model(rec, truth)
    rng = np.random.default_rng(seed)
    medians = []
    for _ in range(trials):
        r = pycolmap.Reconstruction(base)
        for image in r.images.values():
            T = image.cam_from_world().matrix()
            for p in image.points2D:  # a reference into the image: assignment sticks
                if p.has_point3D():
                    Xc = T[:, :3] @ r.points3D[p.point3D_id].xyz + T[:, 3]
                    p.xy = K[:2, :2] @ (Xc[:2] / Xc[2]) + K[:2, 2] + rng.normal(0.0, sigma_px, 2)
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_focal_length = ba.refine_extra_params = ba.refine_principal_point = False
        ba.print_summary = False
        pycolmap.bundle_adjustment(r, ba)
        medians.append(pose_errors(cameras_from_reconstruction(r), truth)["median_rotation_deg"])
    return medians


def main() -> None:
    import pycolmap

    ap = argparse.ArgumentParser()
    ap.add_argument("workdir", type=Path)
    ap.add_argument("gt", type=Path)
    ap.add_argument("--trials", type=int, default=8)
    ap.add_argument("--out", type=Path)
    a = ap.parse_args()
    pycolmap.logging.minloglevel = 2
    truth = load_gt_cameras(a.gt)
    rec = _model(a.workdir)
    res = residuals(rec)
    mad_sigma = float(1.4826 * np.median(np.abs(res - np.median(res, axis=0))))
    doc = {
        "run": {k: v for k, v in pose_errors(cameras_from_reconstruction(rec), truth).items() if k != "sim3"},
        "residual_px": {
            "median_norm": float(np.median(np.linalg.norm(res, axis=1))),
            "rms_norm": float(np.sqrt(np.mean(np.sum(res**2, axis=1)))),
            "robust_sigma_per_axis": mad_sigma,
            "share_over_1px": float(np.mean(np.linalg.norm(res, axis=1) > 1.0)),
        },
        "alignment": alignment_conditioning(rec, truth),
    }
    doc["implied_intrinsics"] = implied_intrinsics(rec, truth)
    shifts = [(0.0, 0.0), (0.0, -1.0), (0.0, -0.5), (0.0, 0.5), (-0.5, 0.0), (0.5, 0.0)]
    doc["principal_point_sensitivity"] = principal_point_sensitivity(rec, truth, shifts)
    floor = noise_floor(rec, truth, mad_sigma, a.trials)
    doc["noise_floor"] = {"sigma_px": mad_sigma, "trials": a.trials, "median_rotation_deg": floor, "median_of_trials": float(np.median(floor))}
    text = json.dumps(doc, indent=1)
    if a.out:
        a.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
