"""Image sampling helpers."""

from __future__ import annotations

import cv2
import numpy as np


def sample_bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray, border=cv2.BORDER_REPLICATE) -> np.ndarray:
    """Sample (H, W, C) float32 `image` at (N,) positions in cv2's pixel convention
    (pixel centres at integers); returns (N, C). cv2.remap limits a map to 32767 rows, so
    the positions are laid out 1024 to a row."""
    n = len(x)
    cols = 1024
    rows = max(1, -(-n // cols))
    pad = rows * cols - n
    mx = np.pad(np.asarray(x, np.float32), (0, pad)).reshape(rows, cols)
    my = np.pad(np.asarray(y, np.float32), (0, pad)).reshape(rows, cols)
    out = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(rows * cols, -1)[:n]


def working_scale(width: int, height: int, scale: float = 1.0, max_size: int = 0) -> float:
    """The factor a photo is resized by for a working copy: `scale`, lowered so that the
    longest side is at most `max_size` pixels (0 = no limit)."""
    return scale if max_size <= 0 else min(scale, max_size / max(width, height))


def read_rgb(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file; FileNotFoundError if it cannot be read."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def rgb_float(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> float32 in [0, 1] (value / 255 in float32)."""
    return rgb.astype(np.float32) / 255.0


def read_rgb_float(path) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1] of an image file."""
    return rgb_float(read_rgb(path))
