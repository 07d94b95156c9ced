"""Multiplane-image geometry: fronto-parallel planes of a reference camera and the
homographies that carry them into any other camera.

An MPI of `D` planes is a stack of RGBA images on the planes z = d_i (i = 0 nearest) of a
reference camera's frame, uniform in inverse depth. Its image grid is the reference
camera's, widened by `pad` on every side (PlaneGrid) so that views beside the reference
still see planes. A target camera sees plane i through the homography H_i that maps target
pixels to plane pixels. Pixel coordinates follow COLMAP (centres at +0.5). An Mpi is a
PlaneGrid with its planes: what the stage writes and the renderer reads.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...geometry.camera import Camera, depth_percentiles


@dataclass(frozen=True)
class PlaneGrid:
    """The planes' camera (the reference, its image widened by `pad` pixels each side)
    and their depths (D,) in scene units, nearest first."""

    camera: Camera
    depths: np.ndarray

    @classmethod
    def around(cls, ref: Camera, near: float, far: float, count: int, pad: int) -> "PlaneGrid":
        K = ref.K.copy()
        K[0, 2] += pad
        K[1, 2] += pad
        cam = Camera(K, ref.R, ref.t, ref.width + 2 * pad, ref.height + 2 * pad, ref.name)
        inv = np.linspace(1.0 / near, 1.0 / far, count)
        return cls(cam, 1.0 / inv)

    def homographies(self, target: Camera) -> np.ndarray:
        """(D, 3, 3): target pixel (COLMAP convention, homogeneous) -> plane pixel."""
        ref = self.camera
        # X_ref = R_rel X_t + t_rel takes target camera coordinates to the reference's
        R_rel = ref.R @ target.R.T
        t_rel = ref.t - R_rel @ target.t
        # a target ray X_t = s K_t^-1 u meets z_ref = d where s (R_rel K_t^-1 u)_z + t_z = d
        Kt_inv = np.linalg.inv(target.K)
        out = np.empty((len(self.depths), 3, 3))
        A = R_rel @ Kt_inv  # X_ref = s A u + t_rel
        a3 = A[2]
        for i, d in enumerate(self.depths):
            # X_ref / s = A u + t_rel (d - t_z)^-1 (a3 . u)... written as one homography:
            # X_ref ~ A u (d - t_z) + t_rel (a3 . u)
            M = A * (d - t_rel[2]) + np.outer(t_rel, a3)
            out[i] = ref.K @ M
        return out

    def depth_in(self, target: Camera) -> tuple[np.ndarray, np.ndarray]:
        """The z-depth in `target` of each plane at each target pixel (u, v) (COLMAP
        convention) as (D,) numerators and the (3,) coefficients of the denominator that
        all planes share: z_i(u, v) = num_i / (c . (u, v, 1))."""
        ref = self.camera
        R_rel = ref.R @ target.R.T
        t_rel = ref.t - R_rel @ target.t
        a3 = (R_rel @ np.linalg.inv(target.K))[2]
        return self.depths - t_rel[2], a3


def plane_bounds(cam: Camera, points: np.ndarray, margin: float = 0.15) -> tuple[float, float] | None:
    """Near and far plane depths for a reference camera from the SfM points it sees: the
    1st and 99th percentile of their depths, widened by `margin` (in inverse depth, a
    share of the range)."""
    bounds = depth_percentiles(cam, points)
    if bounds is None:
        return None
    lo, hi = bounds
    inv_lo, inv_hi = 1.0 / lo, 1.0 / hi
    span = inv_lo - inv_hi
    return float(1.0 / (inv_lo + margin * span)), float(1.0 / max(inv_hi - margin * span, 0.1 * inv_hi))


# confidence of the plane pixels outside the reference's frame (the pad), which only its
# neighbours saw: another MPI's view of them wins wherever it has one
OUTSIDE_CONFIDENCE = 0.01


def reference_confidence(alpha: np.ndarray, pad: int) -> np.ndarray:
    """(D, H, W) how surely the reference saw each plane pixel, from the planes' alpha (D,
    H, W) on a grid widened by `pad` pixels each side: the transmittance from the
    reference up to the plane (1 on and before the first surface it sees, falling to 0
    behind it), times OUTSIDE_CONFIDENCE beyond the reference's frame."""
    trans = np.cumprod(np.concatenate([np.ones_like(alpha[:1]), 1 - alpha[:-1]]), axis=0)
    _, H, W = alpha.shape
    inside = np.full((H, W), OUTSIDE_CONFIDENCE, alpha.dtype)
    inside[pad:H - pad, pad:W - pad] = 1
    return trans * inside


def residual_trust(residual: np.ndarray, scale: float) -> np.ndarray:
    """(D, H, W) in (0, 1]: exp(-residual / scale), from an MPI's fit residual at each
    plane pixel (fit.plane_residuals: mean absolute error, RGB in [0, 1]). NaN, where no
    training view sees the pixel, is trusted as 0: what the MPI holds there is made up, and
    another MPI that saw it wins the blend. scale 0: 1 everywhere."""
    if scale <= 0:
        return np.ones_like(residual)
    return np.exp(-np.nan_to_num(residual, nan=np.inf) / scale)


@dataclass
class Mpi:
    """One multiplane image: its PlaneGrid, (D, H, W, 4) uint8 premultiplied RGBA and
    (D, H, W) uint8 confidence (reference_confidence times residual_trust, times 255;
    None: every plane pixel alike, the MPIs blended by view cost alone)."""

    grid: PlaneGrid
    planes: np.ndarray
    confidence: np.ndarray | None = None

    @classmethod
    def from_rgba(cls, grid: PlaneGrid, rgba: np.ndarray, pad: int | None = None, trust: np.ndarray | None = None) -> "Mpi":
        """From (D, 4, H, W) float RGBA in [0, 1] (straight alpha); with the confidence of
        its reference where `pad` (the grid's widening, pixels each side) is given, times
        `trust` (D, H, W) in [0, 1] where given (residual_trust)."""
        a = rgba[:, 3:4]
        pre = np.concatenate([rgba[:, :3] * a, a], axis=1).transpose(0, 2, 3, 1)
        conf = None
        if pad is not None:
            c = reference_confidence(rgba[:, 3], pad) * (1.0 if trust is None else trust)
            conf = np.clip(np.round(c * 255), 0, 255).astype(np.uint8)
        return cls(grid, np.clip(np.round(pre * 255), 0, 255).astype(np.uint8), conf)
