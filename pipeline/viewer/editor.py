"""The camera-path editor behind the viewer's buttons, usable without a browser.

Keyframes are added from the current view, reordered, deleted, previewed as the frames
the path stage will make of them, saved as a keyframe file and rendered: the render runs
the path and video stages of the workdir's last method with `path.kind=file`.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .keyframes import Keyframe, save_keyframes


@dataclass
class PathEditor:
    """workdir: the ibr workdir; keyframes in path order."""

    workdir: Path
    keyframes: list[Keyframe] = field(default_factory=list)

    def add(self, keyframe: Keyframe, at: int | None = None) -> int:
        """Insert a keyframe (at the end by default); returns its index."""
        i = len(self.keyframes) if at is None else max(0, min(at, len(self.keyframes)))
        self.keyframes.insert(i, keyframe)
        return i

    def delete(self, i: int) -> None:
        del self.keyframes[i]

    def move(self, i: int, by: int) -> int:
        """Move keyframe i by `by` places; returns its new index."""
        j = max(0, min(len(self.keyframes) - 1, i + by))
        self.keyframes.insert(j, self.keyframes.pop(i))
        return j

    def default_file(self) -> Path:
        return Path(self.workdir) / "out" / "camera_path.json"

    def save(self, path: Path | None = None) -> Path:
        return save_keyframes(path or self.default_file(), self.keyframes)

    def frames(self, duration: float, fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What the path stage makes of the keyframes: (F, 3) positions, (F, 3, 3)
        world-to-camera rotations, (F,) vertical fov in degrees."""
        from ..stages.path import PathParams, file_path

        with tempfile.TemporaryDirectory() as tmp:
            f = save_keyframes(Path(tmp) / "k.json", self.keyframes)
            p = PathParams(kind="file", file=str(f), duration=duration, fps=fps)
            return file_path(p, max(2, int(round(duration * fps))))

    def render(self, duration: float = 8.0, fps: float = 30.0, show_progress: bool = False) -> Path:
        """Save the keyframes and run the path and video stages on them with the workdir's
        last run (its photos, method and configuration); returns the MP4."""
        from ..core.config import build_config
        from ..core.run import run_pipeline

        run_doc = json.loads((Path(self.workdir) / "out" / "run.json").read_text())
        path_file = self.save()
        sets = (f'path.kind="file"', f'path.file="{path_file}"', f"path.duration={duration}", f"path.fps={fps}")
        cfg = build_config(None, sets, {("run", "method"): run_doc["config"]["method"]})
        for stage, values in run_doc["config"]["params"].items():
            if stage != "path":
                cfg[stage] = {**values}
        run_pipeline(Path(run_doc["config"]["photos"]), Path(self.workdir), cfg, show_progress=show_progress)
        return Path(self.workdir) / "out" / run_doc["config"]["method"] / "flythrough.mp4"
