"""Renderers: one signature for every proxy.

``render(proxy, camera) -> RenderResult`` with rgb (H, W, 3) float32 in [0, 1], alpha
(H, W) float32 in [0, 1] (coverage; the background fills the rest) and depth (H, W)
float32 z-depth in scene units (0 where nothing was rendered). The same call serves the
video, the evaluation and the tests. `load_proxy(method, inputs)` builds the proxy
object of a method from its stage artifacts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BACKGROUND = np.array([0.5, 0.5, 0.5], np.float32)  # neutral grey where no proxy covers


@dataclass
class RenderResult:
    rgb: np.ndarray
    alpha: np.ndarray
    depth: np.ndarray

    def to_uint8(self) -> np.ndarray:
        """(H, W, 3) uint8."""
        return np.clip(np.round(self.rgb * 255.0), 0, 255).astype(np.uint8)


# Bump a proxy's renderer version when its images change: it is part of the keys of the
# video and evaluate stages, which render with it.
RENDERER_VERSIONS = {"planar": "2", "mesh": "7", "ldi": "2", "gaussians": "1"}


def renderer_fingerprint(source, params, proxy: str | None) -> dict:
    """Stage fingerprint for stages that render: the proxy's renderer version."""
    return {"renderer": proxy, "version": RENDERER_VERSIONS.get(proxy or "", "0")}


def view_costs(sources: list, target, radius: float) -> np.ndarray:
    """(N,) cost of each source camera for rendering `target`: the angle between their
    viewing directions (radians) + the distance between their centres / the scene radius."""
    f = np.array([c.forward for c in sources])
    ang = np.arccos(np.clip(f @ target.forward, -1.0, 1.0))
    dist = np.linalg.norm(np.array([c.center for c in sources]) - target.center, axis=1)
    return ang + dist / max(radius, 1e-12)


def load_proxy(method: str, inputs: dict):
    """The proxy object of `method` (its proxy stage's name) from the artifacts of its
    stages, by stage name."""
    if method == "planar":
        from .planar import PlanarProxy

        return PlanarProxy.load(inputs["planar"], inputs["sfm"])
    if method == "mesh":
        from .mesh import MeshProxy

        return MeshProxy.load(inputs["mesh"], inputs["sfm"], inputs["split"])
    if method == "ldi":
        from .ldi import LdiProxy

        return LdiProxy.load(inputs["ldi"], inputs["sfm"])
    if method == "gaussians":
        from .gaussians import GaussianProxy

        return GaussianProxy.load(inputs["gaussians"], inputs["sfm"])
    raise KeyError(f"no renderer for method {method!r}")


def render(proxy, camera) -> RenderResult:
    """Render `camera` (pipeline.camera.Camera) with any proxy."""
    return proxy.render(camera)
