"""COLMAP dense-workspace arrays (depth and normal maps): the .bin format."""

from __future__ import annotations

import numpy as np


def write_colmap_array(path, array: np.ndarray) -> None:
    """COLMAP's dense .bin: text header 'W&H&C&' then float32, channel-major, row-major."""
    a = np.asarray(array, np.float32)
    if a.ndim == 2:
        a = a[..., None]
    h, w, c = a.shape
    with open(path, "wb") as f:
        f.write(f"{w}&{h}&{c}&".encode())
        f.write(np.ascontiguousarray(a.transpose(2, 0, 1)).astype("<f4").tobytes())


def read_colmap_array(path) -> np.ndarray:
    """Inverse of write_colmap_array: (H, W) or (H, W, C) float32."""
    with open(path, "rb") as f:
        data = f.read()
    fields, pos = [], 0
    for _ in range(3):
        amp = data.index(b"&", pos)
        fields.append(int(data[pos:amp]))
        pos = amp + 1
    w, h, c = fields
    arr = np.frombuffer(data, "<f4", count=w * h * c, offset=pos).reshape(c, h, w).transpose(1, 2, 0)
    return arr[..., 0].copy() if c == 1 else arr.copy()
