"""The sfm stage's parameters (SfmParams) and the parser of given intrinsics."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ...core.errors import InputError
from ...core.params import ParamError, Params, param

Matcher = Literal["auto", "exhaustive", "sequential", "retrieval"]
Mapper = Literal["incremental", "global"]
Loss = Literal["cauchy", "soft_l1", "huber", "trivial"]


@dataclass(frozen=True)
class SfmParams(Params):
    camera_model: str = param("auto", "COLMAP camera model, or auto: PINHOLE when intrinsics are given, else SIMPLE_RADIAL")
    intrinsics: str = param("", "known intrinsics 'fx,fy,cx,cy' in pixels of the original photos, or a K.txt path; fixes the camera; empty: estimated")
    matcher: Matcher = param("auto", "feature matching: auto is exhaustive up to exhaustive_max_images; above, sequential with loop closures for photos in capture order (a video, or names that follow the path), else retrieval")
    exhaustive_max_images: int = param(60, "captures up to this many photos are matched exhaustively", ge=2)
    sequential_overlap: int = param(10, "sequential matching: each photo is matched with this many next ones", ge=1)
    retrieval_neighbors: int = param(25, "retrieval matching: each photo is matched with this many most similar ones (a vocabulary built from the capture)", ge=2)
    mapper: Mapper = param("incremental", "incremental (COLMAP) or global (GLOMAP) mapping")
    global_ba_ratio: float = param(1.4, "incremental mapping adjusts the whole model each time it has grown by this factor in photos or points (COLMAP's default: 1.1); the final robust adjustment follows either way", gt=1.0)
    global_ba_refinements: int = param(1, "rounds of each of incremental mapping's whole-model adjustments, retriangulating and filtering between them (COLMAP's default: up to 5)", ge=1)
    mend_look_alike: bool = param(True, "where the look-alike check finds photos on the wrong side of a scene that looks alike from several sides: choose each photo's side from how nearby photos compare, drop the pairs matched across the sides and map again (kept when the check then finds fewer conflicts and the comparison fewer photos apart)")
    refine_principal_point: Literal["auto", "on", "off"] = param("auto", "refine the principal point in the final bundle adjustment: auto keeps it when well determined")
    refine_loss: Loss = param("cauchy", "robust loss of the final bundle adjustment; trivial is plain least squares")
    refine_loss_scale: float = param(1.0, "residual in pixels where the robust loss starts to discount", gt=0)
    max_features: int = param(8192, "SIFT features per photo", ge=100)
    max_image_size: int = param(1600, "features are extracted from the photo downscaled to at most this many pixels on its longest side (keypoints in full-size pixels)", ge=256)
    accurate_features: bool = param(True, "affine-adapted, domain-size-pooled SIFT (DSP-SIFT): slower extraction, better poses")
    photo_max_size: int = param(1600, "the undistorted photos (and their PINHOLE cameras) are stored at most this many pixels on their longest side, the largest size a later stage reads by default; 0: the size of the input photos", ge=0)
    seed: int = param(0, "random seed of RANSAC and mapping")

    def check(self) -> None:
        if 0 < self.photo_max_size < 64:
            raise ParamError("photo_max_size", str(self.photo_max_size), "must be 0 (the input size) or at least 64 pixels")
        try:
            parse_intrinsics(self.intrinsics)
        except InputError as e:
            raise ParamError("intrinsics", self.intrinsics, str(e)) from None


def parse_intrinsics(text: str) -> tuple[float, float, float, float] | None:
    """'fx,fy,cx,cy' or a K.txt path -> (fx, fy, cx, cy); '' -> None."""
    if not text:
        return None
    p = Path(text)
    if p.suffix.lower() == ".txt" or p.is_file():
        if not p.is_file():
            raise InputError(f"intrinsics file {p} does not exist")
        vals = [float(v) for v in p.read_text().replace(",", " ").split()]
        if len(vals) == 9:
            K = np.array(vals).reshape(3, 3)
            return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        if len(vals) == 4:
            return tuple(vals)  # type: ignore[return-value]
        raise InputError(f"intrinsics file {p}: expected a 3x3 matrix or fx fy cx cy, found {len(vals)} numbers")
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise InputError(f"intrinsics {text!r}: expected fx,fy,cx,cy") from None
    if len(vals) != 4 or min(vals[0], vals[1]) <= 0:
        raise InputError(f"intrinsics {text!r}: expected fx,fy,cx,cy with positive focal lengths")
    return tuple(vals)  # type: ignore[return-value]
