"""Camera-path keyframes as the path stage reads them (`path.kind=file`).

The file: {"keyframes": [{"camera_to_world": 4x4 (OpenCV axes: x right, y down, z
forward), "fov": vertical field of view in degrees}, ...]} in the SfM model's world frame
(pipeline.stages.path.load_keyframes). The viewer's cameras use the same axes (viser
follows OpenCV: +z forward, -y up), so a view is a keyframe as it is.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class Keyframe:
    """camera_to_world (4, 4) float64, OpenCV axes; fov: vertical, degrees."""

    camera_to_world: np.ndarray
    fov: float

    @classmethod
    def from_view(cls, position, wxyz, fov_rad: float) -> "Keyframe":
        """A keyframe from a viewer camera: position (3,), orientation as a (w, x, y, z)
        quaternion of the camera-to-world rotation, vertical fov in radians."""
        w, x, y, z = (float(v) for v in wxyz)
        m = np.eye(4)
        m[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
        m[:3, 3] = np.asarray(position, float)
        return cls(m, float(np.degrees(fov_rad)))

    @property
    def wxyz(self) -> np.ndarray:
        x, y, z, w = Rotation.from_matrix(self.camera_to_world[:3, :3]).as_quat()
        return np.array([w, x, y, z])

    @property
    def position(self) -> np.ndarray:
        return self.camera_to_world[:3, 3].copy()


def to_json(keyframes: list[Keyframe]) -> dict:
    return {"keyframes": [{"camera_to_world": k.camera_to_world.tolist(), "fov": k.fov} for k in keyframes]}


def save_keyframes(path: Path, keyframes: list[Keyframe]) -> Path:
    """Write the keyframe file (atomically); at least 2 keyframes."""
    if len(keyframes) < 2:
        raise ValueError(f"a camera path needs at least 2 keyframes, not {len(keyframes)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(to_json(keyframes), indent=1))
    tmp.replace(path)
    return path
