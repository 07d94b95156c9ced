"""Small helpers around pycolmap: reading models, their points and visibility, setting options."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..geometry.camera import Camera, cameras_from_reconstruction


def read_model(path: Path):
    """Read a COLMAP model folder (binary or text)."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    rec.read(str(path))
    return rec


def model_cameras(path: Path) -> list[Camera]:
    """Registered cameras of an undistorted (PINHOLE) model folder, sorted by image name."""
    return cameras_from_reconstruction(read_model(path))


def model_points(rec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) xyz float64, (N, 3) uint8 rgb, (N,) track length of the model's 3D points."""
    pts = list(rec.points3D.values())
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0, int)
    xyz = np.array([p.xyz for p in pts], np.float64)
    rgb = np.array([p.color for p in pts], np.uint8)
    track = np.array([p.track.length() for p in pts], int)
    return xyz, rgb, track


def point_visibility(rec) -> dict[str, np.ndarray]:
    """Image name -> indices (into `model_points` order) of the 3D points it observes."""
    ids = list(rec.points3D.keys())
    index = {pid: i for i, pid in enumerate(ids)}
    out = {}
    for image in rec.images.values():
        if not image.has_pose:
            continue
        seen = [index[p.point3D_id] for p in image.points2D if p.has_point3D()]
        out[image.name] = np.array(sorted(set(seen)), int)
    return out


def set_option(opts, path: str, value) -> None:
    """Set `opts.a.b.c = value` for path "a.b.c" (pycolmap option objects); an unknown name
    raises AttributeError instead of adding an attribute that nothing reads."""
    *parents, leaf = path.split(".")
    target = opts
    for name in parents:
        target = getattr(target, name)
    getattr(target, leaf)
    setattr(target, leaf, value)
