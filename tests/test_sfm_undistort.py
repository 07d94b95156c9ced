"""Undistortion at a working size (pipeline/stages/sfm/undistort.py) against COLMAP's own."""

import cv2
import numpy as np
import pytest

pycolmap = pytest.importorskip("pycolmap")

from pipeline.stages.sfm.undistort import source_size, undistort_image  # noqa: E402


def _photo(w, h, seed=0):
    """Smooth random texture: detail at several scales, nothing finer than a few pixels."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for cell in (4, 12, 40):
        small = rng.random((h // cell + 2, w // cell + 2, 3)).astype(np.float32)
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    img = (img - img.min()) / (img.max() - img.min())
    return np.round(img * 255).astype(np.uint8)


def _psnr(a, b, margin):
    a = a[margin:-margin, margin:-margin].astype(np.float64)
    b = b[margin:-margin, margin:-margin].astype(np.float64)
    return 10 * np.log10(255**2 / np.mean((a - b) ** 2))


@pytest.mark.parametrize("max_size", [-1, 300])
def test_undistortion_agrees_with_colmaps(max_size):
    w, h = 800, 600
    raw = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 700.0, w, h)
    raw.params = [700.0, 403.0, 297.0, -0.08]
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = max_size
    photo = _photo(w, h)
    theirs, und = pycolmap.undistort_image(options, pycolmap.Bitmap.from_array(photo), raw)
    theirs = np.asarray(theirs.to_array()).reshape(und.height, und.width, 3)
    assert und.model_name == "PINHOLE" and (max_size < 0 or max(und.width, und.height) == max_size)
    ours = undistort_image(photo, raw, und)
    assert ours.shape == theirs.shape
    # the warp is not the identity: the photo itself differs from both
    if max_size < 0:
        assert _psnr(cv2.resize(photo, (und.width, und.height)), theirs, 8) < 30
    assert _psnr(ours, theirs, 8) > 38


def test_the_photo_is_downscaled_before_the_warp():
    raw = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 3000.0, 4000, 3000)
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = 1600
    und = pycolmap.undistort_camera(options, raw)
    assert max(und.width, und.height) == 1600
    assert source_size(raw, und) == (und.width, und.height)  # no distortion: the same size
    options.max_image_size = -1
    full = pycolmap.undistort_camera(options, raw)  # COLMAP's bounds can lose a pixel: 3999 x 2999
    assert max(full.width, full.height) > 3990 and source_size(raw, full) == (4000, 3000)  # never upscaled


def test_a_worker_that_cannot_read_a_photo_fails_naming_it(tmp_path):
    import json
    import subprocess
    import sys

    np.savez(tmp_path / "maps.npz", size=np.array([8, 6]), map_x=np.zeros((6, 8), np.float32), map_y=np.zeros((6, 8), np.float32))
    jobs = [{"maps": str(tmp_path / "maps.npz"), "raw_size": [8, 6], "files": [[str(tmp_path / "missing.png"), str(tmp_path / "out.png"), False]]}]
    (tmp_path / "jobs.json").write_text(json.dumps(jobs))
    res = subprocess.run([sys.executable, "-m", "pipeline.stages.sfm.undistort", str(tmp_path / "jobs.json"), "0", "1"], capture_output=True, text=True)
    assert res.returncode != 0 and "missing.png" in res.stderr
