"""Two-view epipolar geometry: the essential and fundamental matrices of two posed
cameras, and the Sampson distance of matches under either.

Conventions: world-to-camera R (3, 3), t (3,) (x_cam = R X + t, OpenCV axes); x_b^T E x_a = 0
for normalized rays x = (x/z, y/z, 1), x_b^T F x_a = 0 for homogeneous pixels."""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """(3, 3) matrix [v]_x with [v]_x w = v x w."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def essential_matrix(Ra: np.ndarray, ta: np.ndarray, Rb: np.ndarray, tb: np.ndarray) -> np.ndarray:
    """(3, 3) E of cameras a and b (world-to-camera poses): x_b^T E x_a = 0 for the
    normalized rays of one world point."""
    R = Rb @ Ra.T
    t = tb - R @ ta
    return skew(t) @ R


def fundamental_matrix(Ka: np.ndarray, Ra: np.ndarray, ta: np.ndarray, Kb: np.ndarray, Rb: np.ndarray, tb: np.ndarray) -> np.ndarray:
    """(3, 3) F taking camera a's pixels to epipolar lines in camera b's (pinhole K (3, 3))."""
    return np.linalg.inv(Kb).T @ essential_matrix(Ra, ta, Rb, tb) @ np.linalg.inv(Ka)


def sampson_distance(M: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """(N,) first-order geometric distance of matches xa <-> xb (N, 2) from x_b^T M x_a = 0,
    in the units of xa and xb (pixels under F, normalized image units under E; multiply
    the latter by a focal length in pixels for pixels)."""
    ha, hb = np.c_[xa, np.ones(len(xa))], np.c_[xb, np.ones(len(xb))]
    lb, la = ha @ M.T, hb @ M  # epipolar lines in b of the points of a, and in a of b's
    residual = np.abs(np.sum(hb * lb, 1))
    return residual / np.sqrt(lb[:, 0] ** 2 + lb[:, 1] ** 2 + la[:, 0] ** 2 + la[:, 1] ** 2 + 1e-18)
