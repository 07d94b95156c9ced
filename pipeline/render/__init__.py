"""What every renderer returns, and helpers they share.

A method's renderer (pipeline/methods/<name>/render.py) is an object with
``render(camera) -> RenderResult``: rgb (H, W, 3) float32 in [0, 1], alpha (H, W) float32
in [0, 1] (coverage; the background fills the rest) and depth (H, W) float32 z-depth in
scene units (0 where nothing was rendered). The same call serves the video, the
evaluation and the tests. Renderers take plain arrays and cameras; the method's
declaration (pipeline/methods/<name>/__init__.py) reads the artifacts for them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

BACKGROUND = np.array([0.5, 0.5, 0.5], np.float32)  # neutral grey where no proxy covers

# What a proxy stage's `background` parameter may say: auto (the capture's plain
# background, detected at ingest, else grey), a colour, or random (Gaussian training only:
# a new colour each step; rendered as auto).
BackgroundChoice = Literal["auto", "white", "black", "grey", "random"]
BACKGROUND_HELP = (
    "colour where the proxy covers nothing: auto (the plain background detected in the photos, else grey; planar, mesh "
    "and ldi then carry the covered pixels' colours into the empty ones, pipeline.render.empty), white, black, grey"
)
NAMED_BACKGROUNDS = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0), "grey": (0.5, 0.5, 0.5)}


def background_rgb(choice: str, detected) -> np.ndarray:
    """(3,) float32 RGB in [0, 1] for a BackgroundChoice; `detected`: the capture's plain
    background (ingest's Manifest.background) or None."""
    if choice in NAMED_BACKGROUNDS:
        return np.array(NAMED_BACKGROUNDS[choice], np.float32)
    return np.array(detected, np.float32) if detected is not None else BACKGROUND.copy()


@dataclass
class RenderResult:
    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray

    def to_uint8(self) -> np.ndarray:
        """(H, W, 3) uint8."""
        return np.clip(np.round(self.rgb * 255.0), 0, 255).astype(np.uint8)


def view_costs(sources: list, target, radius: float) -> np.ndarray:
    """(N,) cost of each source camera for rendering `target`: the angle between their
    viewing directions (radians) + the distance between their centres / the scene radius."""
    f = np.array([c.forward for c in sources])
    ang = np.arccos(np.clip(f @ target.forward, -1.0, 1.0))
    dist = np.linalg.norm(np.array([c.center for c in sources]) - target.center, axis=1)
    return ang + dist / max(radius, 1e-12)
