"""A plain background, detected from the photos' borders.

An object photographed on a white, black or grey sheet shows that sheet along every photo's
border. The border pixels of all photos (a ring BORDER_SHARE of the shorter side wide, at
a quarter of the photo's size) are pooled; their median colour is the background when it
is nearly grey (chroma under MAX_CHROMA) and at least MIN_SHARE of them lie within
TOLERANCE of it. A room, a street or a textured floor fails the share test.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

BORDER_SHARE = 0.03
TOLERANCE = 0.08  # per channel, colours in [0, 1]
MIN_SHARE = 0.85
MAX_CHROMA = 0.15
MAX_PHOTOS = 60  # spread over the capture; enough to decide


@dataclass(frozen=True)
class Background:
    """rgb: (3,) in [0, 1], the median border colour. share: the share of border pixels
    within TOLERANCE of it. plain: whether it counts as a plain background."""

    rgb: tuple[float, float, float]
    share: float
    plain: bool


def border_pixels(path: Path) -> np.ndarray:
    """(N, 3) float RGB in [0, 1] of a ring along the photo's border (decoded at 1/4 size)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_REDUCED_COLOR_4)
    if bgr is None:
        return np.zeros((0, 3))
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    h, w = rgb.shape[:2]
    b = max(1, int(round(BORDER_SHARE * min(h, w))))
    ring = np.concatenate([rgb[:b].reshape(-1, 3), rgb[-b:].reshape(-1, 3), rgb[b:-b, :b].reshape(-1, 3), rgb[b:-b, -b:].reshape(-1, 3)])
    return ring


def detect_background(paths: list[Path]) -> Background | None:
    """The capture's background from its photos' borders, or None without photos."""
    if not paths:
        return None
    step = max(1, len(paths) // MAX_PHOTOS)
    rings = [border_pixels(p) for p in paths[::step]]
    pixels = np.concatenate([r for r in rings if len(r)]) if any(len(r) for r in rings) else np.zeros((0, 3))
    if len(pixels) == 0:
        return None
    median = np.median(pixels, axis=0)
    share = float(np.mean(np.max(np.abs(pixels - median), axis=1) < TOLERANCE))
    chroma = float(median.max() - median.min())
    return Background(tuple(float(v) for v in median), share, share >= MIN_SHARE and chroma < MAX_CHROMA)
