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
