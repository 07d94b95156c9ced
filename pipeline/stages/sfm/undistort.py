"""Undistorted photos at a working size: each photo area-downscaled first, then warped into
its undistorted PINHOLE camera.

COLMAP's undistorter warps every photo at its input size, downscales the result and writes
it with slow PNG compression: about 1.7 s a 12-megapixel photo. Downscaling first and
warping the small image gives the same picture (the warp is near the identity, so the two
resamplings commute to within interpolation noise) at a fraction of the cost. The
undistorted cameras come from COLMAP (`pycolmap.undistort_camera`, the same cameras its
undistorter writes into the model), so the model and the photos agree.

The photos are read, warped and written by worker processes (`python -m
pipeline.stages.sfm.undistort JOBS.json K N`, fresh interpreters that never load pycolmap):
OpenCV's (or Pillow's) PNG encoder in a process that has loaded pycolmap can crash or
hang, the two bringing different zlib builds.

Conventions: COLMAP pixel coordinates (pixel corners at integers, centres at +0.5) in
`Camera.img_from_cam` / `cam_from_img`; OpenCV's remap takes centres at integers.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np

DIRECT_WARP_MIN_SCALE = 0.75  # above this the warp's bilinear taps do not alias
JPEG_QUALITY = 95
MAX_WORKERS = 4


def source_size(raw_cam, und_cam) -> tuple[int, int]:
    """(w, h) the photo of `raw_cam` is area-downscaled to before the warp: its size times
    the undistorted camera's scale, or its own size where that scale is near 1."""
    s = max(und_cam.width / raw_cam.width, und_cam.height / raw_cam.height)
    if s >= DIRECT_WARP_MIN_SCALE:
        return raw_cam.width, raw_cam.height
    return max(1, round(raw_cam.width * s)), max(1, round(raw_cam.height * s))


def warp_maps(raw_cam, und_cam, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) float32 x and y maps for cv2.remap: for each pixel of `und_cam` (W x H), where
    it lies in the photo of `raw_cam` (pycolmap cameras) downscaled to `size` (w, h)."""
    w, h = und_cam.width, und_cam.height
    u, v = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
    rays = np.asarray(und_cam.cam_from_img(np.stack([u.ravel(), v.ravel()], axis=1)), np.float64).reshape(-1, 2)
    xyz = np.concatenate([rays, np.ones((len(rays), 1))], axis=1)
    xy = np.asarray(raw_cam.img_from_cam(xyz), np.float64).reshape(-1, 2)
    sx, sy = size[0] / raw_cam.width, size[1] / raw_cam.height
    map_x = (xy[:, 0] * sx - 0.5).reshape(h, w).astype(np.float32)
    map_y = (xy[:, 1] * sy - 0.5).reshape(h, w).astype(np.float32)
    return map_x, map_y


def warp(image: np.ndarray, size: tuple[int, int], map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    """(H, W[, C]) uint8 photo area-downscaled to `size` (w, h), then remapped (bilinear;
    edge pixels repeated where the warp reaches past the photo)."""
    if size != (image.shape[1], image.shape[0]):
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def undistort_image(image: np.ndarray, raw_cam, und_cam) -> np.ndarray:
    """(H, W[, C]) uint8 photo of `raw_cam` -> the same scene seen by `und_cam`."""
    if (image.shape[1], image.shape[0]) != (raw_cam.width, raw_cam.height):
        raise ValueError(f"photo is {image.shape[1]}x{image.shape[0]}, its camera {raw_cam.width}x{raw_cam.height}")
    size = source_size(raw_cam, und_cam)
    return warp(image, size, *warp_maps(raw_cam, und_cam, size))


_MAPS: dict[str, tuple[tuple[int, int], np.ndarray, np.ndarray]] = {}  # per worker process


def _run_job(job: dict) -> None:
    """One photo and its mask: read, undistort with its camera's saved maps, write."""
    maps_file = job["maps"]
    if maps_file not in _MAPS:
        with np.load(maps_file) as z:
            _MAPS[maps_file] = (tuple(int(v) for v in z["size"]), z["map_x"], z["map_y"])
    size, map_x, map_y = _MAPS[maps_file]
    for src, dst, grey in job["files"]:
        image = cv2.imread(src, cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
        if image is None:
            raise OSError(f"cannot read {src}")
        if [image.shape[1], image.shape[0]] != list(job["raw_size"]):
            raise ValueError(f"{src} is {image.shape[1]}x{image.shape[0]}, its camera {job['raw_size'][0]}x{job['raw_size'][1]}")
        params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if dst.lower().endswith((".jpg", ".jpeg")) else [cv2.IMWRITE_PNG_COMPRESSION, 1]
        if not cv2.imwrite(dst, warp(image, size, map_x, map_y), params):
            raise OSError(f"could not write {dst}")


def undistort_photos(rec, und_rec, images: Path, out: Path, work: Path, masks: Path | None = None, masks_out: Path | None = None, progress=None) -> None:
    """Every image of `und_rec` (the undistorted model of `rec`, images matched by name):
    its photo from `images` undistorted into `out`, and its mask (masks/<name>.png) into
    `masks_out` where `masks` is given. work: a folder for the warp maps and job list.
    progress: called once per photo."""
    raw_by_name = {im.name: im for im in rec.images.values()}
    out.mkdir(parents=True, exist_ok=True)
    if masks is not None:
        masks_out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    maps: dict[int, str] = {}
    jobs = []
    for im in sorted(und_rec.images.values(), key=lambda i: i.name):
        raw_cam = rec.cameras[raw_by_name[im.name].camera_id]
        und_cam = und_rec.cameras[im.camera_id]
        if im.camera_id not in maps:
            size = source_size(raw_cam, und_cam)
            map_x, map_y = warp_maps(raw_cam, und_cam, size)
            maps[im.camera_id] = str(work / f"maps_{im.camera_id}.npz")
            np.savez(maps[im.camera_id], size=np.array(size), map_x=map_x, map_y=map_y)
        files = [[str(images / im.name), str(out / im.name), False]]
        if masks is not None:
            files.append([str(masks / f"{im.name}.png"), str(masks_out / f"{im.name}.png"), True])
        jobs.append({"maps": maps[im.camera_id], "raw_size": [raw_cam.width, raw_cam.height], "files": files})
    jobs_file = work / "jobs.json"
    jobs_file.write_text(json.dumps(jobs))
    n = max(1, min(MAX_WORKERS, os.cpu_count() or 1, len(jobs)))
    root = str(Path(__file__).resolve().parents[3])
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    logs = [work / f"worker_{k}.log" for k in range(n)]
    workers = []
    for k in range(n):
        with logs[k].open("w") as log:
            cmd = [sys.executable, "-m", __name__, str(jobs_file), str(k), str(n)]
            workers.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log, text=True, env=env))
    lock = threading.Lock()

    def relay(worker) -> None:
        for _ in worker.stdout:  # a line a photo
            if progress is not None:
                with lock:
                    progress()

    threads = [threading.Thread(target=relay, args=(w,), daemon=True) for w in workers]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    failed = [(k, w.wait()) for k, w in enumerate(workers) if w.wait() != 0]
    if failed:
        detail = "; ".join((logs[k].read_text().strip().splitlines() or [f"exit status {rc}"])[-1] for k, rc in failed)
        raise RuntimeError(f"undistorting the photos failed: {detail}")


def main(argv: list[str]) -> None:
    """Worker: the jobs k, k + n, k + 2n, ... of a job list; a line on stdout per photo."""
    jobs_file, k, n = argv[0], int(argv[1]), int(argv[2])
    cv2.setNumThreads(1)
    for job in json.loads(Path(jobs_file).read_text())[k::n]:
        _run_job(job)
        print(job["files"][0][1], flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
