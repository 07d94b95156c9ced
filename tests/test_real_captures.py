"""SfM on the real photo sets in ../shared/data (skipped where that folder is absent):
Herz-Jesu-P8 against its measured cameras (the issue's accuracy goal), Kermit against
Bundler's reconstruction, the beer video as one continuous camera path."""

import json
from pathlib import Path

import numpy as np
import pytest

from conftest import shared_dataset
from pipeline.core.cache import Cache
from pipeline.geometry.camera import Camera, intrinsics
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline
from pipeline.io.colmap import model_cameras
from pipeline.eval.poses import load_gt_cameras, pose_errors
from pipeline.geometry.transforms import rotation_angle_deg


def _sfm_dir(photos: Path, workdir: Path) -> Path:
    records, _ = run_pipeline(photos, workdir, build_config(None, (), {}), until="sfm", show_progress=False)
    key = next(r.key for r in records if r.stage == "sfm")
    return Cache(workdir).path("sfm", key)


def _sfm_cameras(photos: Path, workdir: Path) -> list[Camera]:
    return model_cameras(_sfm_dir(photos, workdir) / "sparse" / "0")


def read_bundler_cameras(bundle_out: Path, names: list[str], width: int, height: int) -> dict[str, Camera]:
    """A Bundler v0.3 bundle.out -> {name: Camera} in OpenCV axes, for the cameras it
    registered (focal length > 0). Camera i is names[i]; distortion is dropped."""
    lines = [ln for ln in bundle_out.read_text().splitlines() if not ln.startswith("#")]
    n = int(lines[0].split()[0])
    flip = np.diag([1.0, -1.0, -1.0])  # Bundler cameras look down -z with y up
    out = {}
    for i in range(n):
        block = [[float(v) for v in ln.split()] for ln in lines[1 + 5 * i : 6 + 5 * i]]
        f = block[0][0]
        if f > 0:
            R, t = np.array(block[1:4]), np.array(block[4])
            out[names[i]] = Camera(intrinsics(f, f, width / 2, height / 2), flip @ R, flip @ t, width, height, names[i])
    return out


@pytest.mark.slow
def test_herzjesu_poses_meet_the_goal(tmp_path):
    photos = shared_dataset("herzjesu_p8")
    err = pose_errors(_sfm_cameras(photos, tmp_path / "w"), load_gt_cameras(photos / "ground_truth_cameras.json"))
    assert err["registered"] == err["total"] == 8
    assert err["median_rotation_deg"] <= 0.1  # issue 2: <= 0.1 deg without intrinsics
    assert err["median_center_error_rel"] <= 0.001  # and <= 0.1 % of the extent


@pytest.mark.slow
def test_kermit_agrees_with_bundler(tmp_path):
    photos = shared_dataset("kermit")
    names = sorted(p.name for p in (photos / "images").iterdir())
    cams = _sfm_cameras(photos, tmp_path / "w")
    assert len(cams) == 11
    bundler = read_bundler_cameras(photos / "reference_bundle.out", names, 640, 480)
    assert len(bundler) == 9  # Bundler itself left two photos out
    # Bundler is a reference, not the truth (2008, its own distortion model): agreement
    # on the rotation between every two cameras, which needs no alignment; measured 0.56 deg
    assert pose_errors(cams, bundler)["median_relative_rotation_deg"] < 1.0


@pytest.mark.slow
def test_beer_video_is_one_continuous_path(tmp_path):
    photos = shared_dataset("beer")
    sfm = _sfm_dir(photos, tmp_path / "w")
    cams = sorted(model_cameras(sfm / "sparse" / "0"), key=lambda c: c.name)
    assert len(cams) == 71
    # more than exhaustive_max_images: the sequential matcher (with pycolmap 4.2 it needs the
    # retry with fewer neighbours here; the report says so)
    assert json.loads((sfm / "report.json").read_text())["matcher"].startswith("sequential")
    # consecutive video frames: small turns and no jumps (a symmetric can invites a flip:
    # the reference model in the folder has three, where frames that share no points turn
    # by ~170 deg: benchmarks/reference_model.py)
    turns = [rotation_angle_deg(a.R, b.R) for a, b in zip(cams[:-1], cams[1:])]
    steps = np.linalg.norm(np.diff([c.center for c in cams], axis=0), axis=1)
    assert max(turns) < 20.0
    assert steps.max() < 5 * np.median(steps)
    # against the reference run by run: between its jumps it is a model of the same frames
    # (measured 0.36-1.22 deg median per run, benchmarks/reference_model.py)
    ref = sorted(model_cameras(photos / "reference_sparse_full_res" / "0"), key=lambda c: c.name)
    assert [c.name for c in ref] == [c.name for c in cams]
    cuts = [0] + [i + 1 for i in range(len(ref) - 1) if rotation_angle_deg(ref[i].R, ref[i + 1].R) > 20.0] + [len(ref)]
    assert len(cuts) - 2 == 3  # the reference's own jumps
    runs = list(zip(cuts, cuts[1:]))
    for s, e in runs:
        assert pose_errors(cams[s:e], {c.name: c for c in ref[s:e]})["median_rotation_deg"] < 2.0
    # the video passes each side twice (runs 1 and 3, 2 and 4): aligned together, the passes
    # agree only where the loops between them are closed (measured 0.37-0.41 deg; 0.73-1.01
    # with the path matched again without the loop closures)
    for first, second in ((0, 2), (1, 3)):
        idx = [*range(*runs[first]), *range(*runs[second])]
        truth = {ref[i].name: ref[i] for i in idx}
        assert pose_errors([cams[i] for i in idx], truth)["median_rotation_deg"] < 0.6
