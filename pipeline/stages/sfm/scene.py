"""The sfm artifact's scene frame (scene.json), its nerfstudio cameras (transforms.json)
and its typed reader (SfmScene), which every later stage reads the capture through."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ...core.cache import Artifact
from ...geometry.camera import Camera, cameras_from_reconstruction, opengl_c2w
from ...io.colmap import model_points, point_visibility, read_model


def scene_frame(cameras: list[Camera], points: np.ndarray) -> dict:
    """A normalized frame: centre of interest, up vector and radius.

    up: the mean of the cameras' up directions (-y in OpenCV axes). centre: the median
    of the 3D points in front of the cameras (the camera centroid when there are none).
    radius: the 90th percentile of camera distances from the centre.
    normalized_from_world: (4, 4) similarity taking the centre to 0, up to +z, radius to 1.
    """
    centers = np.array([c.center for c in cameras])
    up = -np.mean([c.R[1] for c in cameras], axis=0)
    up /= max(np.linalg.norm(up), 1e-12)
    center = np.median(points, axis=0) if len(points) >= 10 else centers.mean(axis=0)
    radius = float(np.percentile(np.linalg.norm(centers - center, axis=1), 90))
    if radius < 1e-9:
        radius = float(np.percentile(np.linalg.norm(points - center, axis=1), 90)) if len(points) else 1.0
    z = up
    x = np.cross(np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    s = 1.0 / max(radius, 1e-12)
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = -s * R @ center
    extent = float(np.max(np.linalg.norm(centers[:, None] - centers[None], axis=-1))) if len(centers) > 1 else 0.0
    return {
        "center": center.tolist(),
        "up": up.tolist(),
        "radius": radius,
        "camera_extent": extent,
        "normalized_from_world": M.tolist(),
    }


def transforms_json(cameras: list[Camera]) -> dict:
    """nerfstudio-style transforms.json (OpenGL camera axes, per-frame intrinsics)."""

    def intrinsics(c: Camera) -> dict:
        return {"fl_x": c.K[0, 0], "fl_y": c.K[1, 1], "cx": c.K[0, 2], "cy": c.K[1, 2], "w": c.width, "h": c.height}

    frames = [{"file_path": f"images/{c.name}", "transform_matrix": opengl_c2w(c).tolist(), **intrinsics(c)} for c in cameras]
    return {
        "camera_model": "OPENCV",
        **intrinsics(cameras[0]),
        "k1": 0.0,
        "k2": 0.0,
        "p1": 0.0,
        "p2": 0.0,
        "frames": frames,
    }


@dataclass(frozen=True)
class SceneFrame:
    """The scene's normalized frame (scene.json): centre of interest (3,), up (3,) unit,
    radius (the 90th percentile of camera distances from the centre, scene units),
    camera_extent (largest distance between two cameras) and normalized_from_world (4, 4),
    the similarity taking the centre to 0, up to +z and the radius to 1."""

    center: np.ndarray
    up: np.ndarray
    radius: float
    camera_extent: float
    normalized_from_world: np.ndarray

    def to_json(self) -> dict:
        return {
            "center": self.center.tolist(),
            "up": self.up.tolist(),
            "radius": self.radius,
            "camera_extent": self.camera_extent,
            "normalized_from_world": self.normalized_from_world.tolist(),
        }


class SfmScene:
    """The typed contents of an sfm artifact: the undistorted model, its photos and frame.

    cameras: registered cameras (PINHOLE, at the undistorted photos' size), sorted by name.
    """

    def __init__(self, artifact: Artifact):
        self.artifact = artifact

    @cached_property
    def reconstruction(self):
        """The undistorted pycolmap Reconstruction (sparse/0)."""
        return read_model(self.artifact.file("sparse/0"))

    @cached_property
    def cameras(self) -> list[Camera]:
        return cameras_from_reconstruction(self.reconstruction)

    def camera(self, name: str) -> Camera:
        return self.cameras_by_name[name]

    @cached_property
    def cameras_by_name(self) -> dict[str, Camera]:
        return {c.name: c for c in self.cameras}

    @cached_property
    def frame(self) -> SceneFrame:
        d = json.loads(self.artifact.file("scene.json").read_text())
        return SceneFrame(
            np.asarray(d["center"], float), np.asarray(d["up"], float), float(d["radius"]),
            float(d.get("camera_extent", 0.0)), np.asarray(d["normalized_from_world"], float),
        )

    @property
    def radius(self) -> float:
        return self.frame.radius

    @cached_property
    def report(self) -> dict:
        """report.json: registered / unregistered names, points, reprojection error, matcher."""
        return json.loads(self.artifact.file("report.json").read_text())

    @property
    def registered(self) -> list[str]:
        return list(self.report["registered"])

    @cached_property
    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) xyz float64, (N, 3) uint8 rgb, (N,) track length of the 3D points."""
        return model_points(self.reconstruction)

    @cached_property
    def visibility(self) -> dict[str, np.ndarray]:
        """Image name -> indices into `points` of the 3D points it observes."""
        return point_visibility(self.reconstruction)

    def image_path(self, name: str) -> Path:
        """The undistorted photo of a registered image."""
        return self.artifact.file("images/" + name)

    def image(self, name: str) -> np.ndarray:
        """(H, W, 3) float32 RGB in [0, 1] of an undistorted photo."""
        from ...io.images import read_rgb_float

        return read_rgb_float(self.image_path(name))

    def iter_views(self, names, max_size: int = 0, scale: float = 1.0):
        """(camera, (H, W, 3) float32 photo) of the registered images among `names`, by
        name, one at a time: each photo downscaled by `scale` and to at most `max_size`
        pixels on its longest side (0: no limit), its camera scaled with it."""
        import cv2

        from ...io.images import working_scale

        wanted = set(names)
        for c in self.cameras:
            if c.name not in wanted:
                continue
            img = self.image(c.name)
            s = working_scale(c.width, c.height, scale, max_size)
            if s < 1:
                w, h = max(1, round(c.width * s)), max(1, round(c.height * s))
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
                c = c.scaled(w, h)
            yield c, img

    @property
    def has_masks(self) -> bool:
        """Whether the photos carry masks (they had alpha channels; masks/<name>.png)."""
        return self.artifact.file("masks").is_dir()

    def mask(self, name: str, width: int | None = None, height: int | None = None) -> np.ndarray | None:
        """(H, W) float32 opacity in [0, 1] of an undistorted photo (1: the subject), at
        width x height when given (area-averaged); None when the capture has no masks."""
        import cv2

        if not self.has_masks:
            return None
        m = cv2.imread(str(self.artifact.file(f"masks/{name}.png")), cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise FileNotFoundError(f"the mask of {name} is missing from {self.artifact.path}")
        m = m.astype(np.float32) / 255.0
        if width is not None and (m.shape[1], m.shape[0]) != (width, height):
            m = cv2.resize(m, (width, height), interpolation=cv2.INTER_AREA)
        return m

    def views(self, names, max_size: int = 0, scale: float = 1.0) -> list[tuple[Camera, np.ndarray]]:
        """list(iter_views(...)): every photo is downscaled as it is read, so only the
        working copies are ever held."""
        return list(self.iter_views(names, max_size, scale))


def read_sfm(artifact: Artifact) -> SfmScene:
    return SfmScene(artifact)
