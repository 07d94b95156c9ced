"""Pinhole cameras in the OpenCV convention.

Axes: x right, y down, z forward (the camera looks along +z). Extrinsics are
world-to-camera: ``x_cam = R @ x_world + t``. Intrinsics ``K`` are in pixels with
COLMAP's pixel convention: the centre of the top-left pixel is at (0.5, 0.5), so
pixel (row i, column j) has its centre at ``u = j + 0.5, v = i + 0.5``.
Conversions to OpenGL/NeRF axes (y up, z backward) happen only at import/export edges
(`opengl_from_opencv`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Flips y and z: camera-to-world in OpenCV axes times this gives OpenGL axes, and back.
OPENGL_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Camera:
    """A pinhole camera.

    K: (3, 3) float64 intrinsics in pixels. R: (3, 3) float64 world-to-camera rotation.
    t: (3,) float64 world-to-camera translation (metres or scene units).
    width, height: image size in pixels. name: the image name, if any.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    name: str = field(default="", compare=False)

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates: ``-R^T t``."""
        return -self.R.T @ self.t

    @property
    def forward(self) -> np.ndarray:
        """(3,) unit viewing direction (+z of the camera) in world coordinates."""
        return self.R[2].copy()

    @property
    def world_to_camera(self) -> np.ndarray:
        """(4, 4) world-to-camera matrix."""
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    @property
    def camera_to_world(self) -> np.ndarray:
        """(4, 4) camera-to-world matrix (OpenCV camera axes)."""
        m = np.eye(4)
        m[:3, :3] = self.R.T
        m[:3, 3] = self.center
        return m

    @classmethod
    def from_camera_to_world(cls, c2w: np.ndarray, K: np.ndarray, width: int, height: int, name: str = "") -> "Camera":
        """Build from a (4, 4) or (3, 4) camera-to-world matrix in OpenCV axes."""
        c2w = np.asarray(c2w, dtype=np.float64)
        R = c2w[:3, :3].T
        t = -R @ c2w[:3, 3]
        return cls(np.asarray(K, np.float64), R, t, int(width), int(height), name)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) world points. Returns (N, 2) pixel coordinates (u, v) and (N,) depth z.

        Points behind the camera get their (meaningless) projection; test ``z > 0``.
        """
        cam = points @ self.R.T + self.t
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam[:, :2] / z[:, None]) * np.array([self.K[0, 0], self.K[1, 1]]) + self.K[:2, 2]
            uv[:, 0] += self.K[0, 1] * cam[:, 1] / z
        return uv, z

    def in_frame(self, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(N,) bool: the projections (uv, z) of `project` lie in front of the camera and
        inside the image, 0 <= u < width and 0 <= v < height."""
        with np.errstate(invalid="ignore"):
            return (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < self.width) & (uv[:, 1] >= 0) & (uv[:, 1] < self.height)

    def unproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates with (N,) z-depth -> (N, 3) world points."""
        ones = np.ones((uv.shape[0], 1))
        rays = np.concatenate([uv, ones], axis=1) @ np.linalg.inv(self.K).T
        cam = rays * depth[:, None]
        return (cam - self.t) @ self.R

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) world-space ray directions through pixel centres, scaled so camera z = 1.

        Multiplying by a z-depth map gives world offsets from the camera centre.
        """
        j, i = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        pix = np.stack([j, i, np.ones_like(j)], axis=-1)
        cam = pix @ np.linalg.inv(self.K).T
        return cam @ self.R

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera resampled to another image size (intrinsics scaled per axis)."""
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0] *= sx
        K[1] *= sy
        return Camera(K, self.R, self.t, int(width), int(height), self.name)

    @property
    def fov_y_deg(self) -> float:
        """Vertical field of view in degrees."""
        return float(np.degrees(2 * np.arctan(self.height / (2 * self.K[1, 1]))))

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "R_world_to_cam": self.R.tolist(),
            "t_world_to_cam": self.t.tolist(),
            "center": self.center.tolist(),
        }

    @classmethod
    def from_json(cls, d: dict, name: str = "") -> "Camera":
        return cls(
            np.asarray(d["K"], np.float64),
            np.asarray(d["R_world_to_cam"], np.float64),
            np.asarray(d["t_world_to_cam"], np.float64),
            int(d["width"]),
            int(d["height"]),
            d.get("name", name) or name,
        )


def depth_percentiles(cam: Camera, points: np.ndarray, lo: float = 1, hi: float = 99) -> tuple[float, float] | None:
    """The lo-th and hi-th percentiles of the z-depths (scene units) of the (N, 3) world
    points in front of `cam`; None with fewer than 10 of them."""
    if len(points) < 10:
        return None
    _, z = cam.project(points)
    z = z[z > 0]
    if len(z) < 10:
        return None
    return float(np.percentile(z, lo)), float(np.percentile(z, hi))


def intrinsics(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) intrinsics matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """World-to-camera rotation R (3, 3) of a camera at `eye` looking at `target`.

    `up` is the world's up direction; the camera's y axis points down, away from it.
    """
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= n
    y = np.cross(z, x)
    return np.stack([x, y, z])


def cameras_from_reconstruction(rec) -> list[Camera]:
    """Registered images of a pycolmap Reconstruction with PINHOLE-like cameras, sorted by name.

    Only the pinhole part of each camera is kept; call it on an undistorted model.
    """
    out = []
    for image in rec.images.values():
        if not image.has_pose:
            continue
        cam = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        out.append(
            Camera(
                np.asarray(cam.calibration_matrix(), np.float64),
                np.asarray(pose.rotation.matrix(), np.float64),
                np.asarray(pose.translation, np.float64),
                int(cam.width),
                int(cam.height),
                image.name,
            )
        )
    return sorted(out, key=lambda c: c.name)


def opengl_c2w(camera: Camera) -> np.ndarray:
    """(4, 4) camera-to-world in OpenGL/NeRF camera axes (x right, y up, z backward)."""
    return camera.camera_to_world @ OPENGL_FROM_OPENCV


def camera_from_opengl_c2w(c2w_gl: np.ndarray, K: np.ndarray, width: int, height: int, name: str = "") -> Camera:
    """Inverse of `opengl_c2w`."""
    c2w = np.asarray(c2w_gl, np.float64).copy()
    if c2w.shape == (3, 4):
        c2w = np.vstack([c2w, [0, 0, 0, 1]])
    return Camera.from_camera_to_world(c2w @ OPENGL_FROM_OPENCV, K, width, height, name)
