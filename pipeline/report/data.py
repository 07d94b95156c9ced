"""What a report shows, read from a workdir: each method's last run and its artifacts.

Every `ibr run` writes `out/<method>/run.json` (the configuration and the key of every
stage it used); the artifacts come from the cache by those keys, through the stages'
typed readers. Nothing is computed here.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.cache import Artifact, Cache, folder_size
from ..geometry.camera import Camera

MAX_POINTS = 4000  # sparse points drawn in the camera maps


@dataclass
class MethodRun:
    """One method's last run in a workdir. stages: [{"stage", "key", "computed",
    "seconds", "size" (bytes) or None where the artifact is gone}]."""

    method: str
    out_dir: Path
    run: dict
    artifacts: dict[str, Artifact]
    stages: list[dict]

    @property
    def metrics(self) -> dict | None:
        art = self.artifacts.get("evaluate")
        return json.loads(art.file("metrics.json").read_text()) if art else None

    @property
    def fit(self) -> dict | None:
        art = self.artifacts.get("fit")
        return json.loads(art.file("fit.json").read_text()) if art else None

    @property
    def seconds(self) -> float:
        return float(sum(s["seconds"] for s in self.stages))


def method_runs(workdir: Path) -> list[MethodRun]:
    """Every method with an `out/<method>/run.json`, in name order."""
    out = Path(workdir) / "out"
    cache = Cache(workdir)
    runs = []
    for doc_path in sorted(out.glob("*/run.json")):
        doc = json.loads(doc_path.read_text())
        arts, rows = {}, []
        for s in doc["stages"]:
            state, _ = cache.verify(s["stage"], s["key"])
            if state == "ok":
                arts[s["stage"]] = cache.load(s["stage"], s["key"])
            size = folder_size(cache.path(s["stage"], s["key"])) if state == "ok" else None
            rows.append({**s, "size": size})
        runs.append(MethodRun(doc["config"]["method"], doc_path.parent, doc, arts, rows))
    return runs


@dataclass
class CameraMap:
    """Cameras, sparse points and the fly-through in the scene's normalized frame (the
    centre of interest at 0, up along +z, the scene radius 1): points (N, 3), train and
    test centres (T, 3) with viewing directions (T, 3), path positions (F, 3)."""

    points: np.ndarray
    train: np.ndarray
    train_dirs: np.ndarray
    test: np.ndarray
    test_dirs: np.ndarray
    path: np.ndarray


def camera_map(sfm, split, path_cameras: list[Camera]) -> CameraMap:
    """The CameraMap of an sfm artifact's cameras and points and a path stage's cameras
    (pipeline.stages.path.load_path), so the plot shows the path that was rendered."""
    M = sfm.frame.normalized_from_world
    to = lambda X: (np.asarray(X, float).reshape(-1, 3) @ M[:3, :3].T + M[:3, 3])  # noqa: E731
    rot = M[:3, :3] / np.linalg.norm(M[:3, 0])
    xyz = sfm.points[0]
    if len(xyz) > MAX_POINTS:
        xyz = xyz[np.random.default_rng(0).choice(len(xyz), MAX_POINTS, replace=False)]
    by = sfm.cameras_by_name
    train = [by[n] for n in split.train if n in by]
    test = [by[n] for n in split.test if n in by]

    def dirs(cams):
        return np.array([rot @ c.forward for c in cams]).reshape(-1, 3)

    return CameraMap(
        to(xyz), to([c.center for c in train]), dirs(train), to([c.center for c in test]), dirs(test),
        to([c.center for c in path_cameras]),
    )
