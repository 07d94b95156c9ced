"""How well can poses be scored on a capture? Alignment conditioning and a noise floor.

    .venv/bin/python benchmarks/sfm_floor.py WORKDIR GT.json [--trials 8] [--out FILE.json]

WORKDIR holds an `ibr run --until sfm` of the capture whose ground truth is GT.json (run
with the true K fixed, `--intrinsics ... --camera-model PINHOLE`, for the floor to mean
what it says). Three things:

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
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.camera import cameras_from_reconstruction  # noqa: E402
from pipeline.eval_poses import load_gt_cameras, match_names, pose_errors  # noqa: E402
from pipeline.geometry import rotation_angle_deg  # noqa: E402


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
                out.append(cam.img_from_cam(T[:, :3] @ rec.points3D[p.point3D_id].xyz + T[:, 3]) - p.xy)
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


def noise_floor(rec, truth, sigma_px: float, trials: int, seed: int = 0) -> list[float]:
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
    floor = noise_floor(rec, truth, mad_sigma, a.trials)
    doc["noise_floor"] = {"sigma_px": mad_sigma, "trials": a.trials, "median_rotation_deg": floor, "median_of_trials": float(np.median(floor))}
    text = json.dumps(doc, indent=1)
    if a.out:
        a.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
