"""Rigid and similarity alignment, rotation distances."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import Camera


@dataclass(frozen=True)
class Sim3:
    """x_dst = scale * R @ x_src + t. R: (3, 3), t: (3,)."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) -> (N, 3)."""
        return self.scale * points @ self.R.T + self.t

    def apply_to_camera(self, cam: Camera) -> Camera:
        """The camera moved with the scene: it sees sim.apply(X) where cam saw X, at the same
        pixel (world-to-camera R composed with R^T, centre mapped; intrinsics and name kept)."""
        R = cam.R @ self.R.T
        return Camera(cam.K, R, -R @ self.apply(cam.center[None])[0], cam.width, cam.height, cam.name)

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.scale * self.R
        m[:3, 3] = self.t
        return m


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> Sim3:
    """Least-squares similarity taking (N, 3) `src` onto (N, 3) `dst` (Umeyama 1991).

    Needs N >= 3 points not all on a line; raises ValueError otherwise.
    """
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"umeyama needs two (N>=3, 3) arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs**2).sum() / len(src)
    if var_s < 1e-18:
        raise ValueError("umeyama: the source points coincide")
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    if D[1] < 1e-12 * max(D[0], 1e-300):
        raise ValueError("umeyama: the points are collinear; the rotation is undetermined")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(D) @ S) / var_s) if with_scale else 1.0
    t = mu_d - scale * R @ mu_s
    return Sim3(scale, R, t)


def rotation_angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle in degrees of the relative rotation Ra^T Rb.

    atan2(sin, cos) with the sine from the antisymmetric part: arccos of the trace alone
    loses the small angles that pose errors are (at 0.03 deg, cos differs from 1 by 1e-7,
    which is the size of the rounding in a rotation given to 6 digits, as Strecha's are).
    """
    M = Ra.T @ Rb
    sin = 0.5 * np.linalg.norm([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    cos = 0.5 * (np.trace(M) - 1.0)
    return float(np.degrees(np.arctan2(sin, cos)))


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (4,) unit quaternion (w, x, y, z) with w >= 0."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """(4,) quaternion (w, x, y, z) -> (3, 3) rotation."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = q
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def is_rotation(R: np.ndarray, tol: float = 1e-4) -> bool:
    """True when R is orthonormal with determinant +1, to `tol`."""
    R = np.asarray(R, np.float64)
    return R.shape == (3, 3) and np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
