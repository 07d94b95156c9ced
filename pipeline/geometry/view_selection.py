"""Choosing cameras among a capture's views."""

from __future__ import annotations

import numpy as np

from .camera import Camera


def spread_cameras(cams: list[Camera], k: int) -> list[int]:
    """Indices of min(k, N) cameras spread over the capture, in the order chosen:
    farthest-point sampling of the centres, starting from the camera nearest their
    centroid."""
    c = np.array([cam.center for cam in cams])
    k = min(k, len(cams))
    chosen = [int(np.argmin(np.linalg.norm(c - c.mean(axis=0), axis=1)))]
    d = np.linalg.norm(c - c[chosen[0]], axis=1)
    while len(chosen) < k:
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.linalg.norm(c - c[i], axis=1))
    return chosen
