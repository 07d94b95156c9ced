"""planar: one plane per training photo (Photo Tourism, Snavely, Seitz & Szeliski 2006).

Each plane is fitted to the SfM points its photo observes: RANSAC on 3-point samples
(inlier threshold a fraction of the median depth), then least squares (SVD) on the
inliers. Where the points are few, or the fit is degenerate (fewer than half the points
inliers, or a plane seen nearly edge-on), the plane is fronto-parallel at the median
point depth.

Output: `planes.json` {"views": [{"name", "normal": (3,), "offset": d, "kind": "fit" |
"fronto", "points", "inliers"}]} with planes n . X + d = 0 in world coordinates, n facing
the camera (n . C + d > 0 for the photo's centre C).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ...core.cache import Artifact
from ...core.params import Params, param
from ...core.stage import Stage, StageContext
from ...geometry.camera import Camera
from ...render import BACKGROUND_HELP, BackgroundChoice
from ...stages.sfm import read_sfm
from ...stages.split import read_split


@dataclass(frozen=True)
class PlanarParams(Params):
    min_points: int = param(20, "a photo seeing fewer SfM points gets a fronto-parallel plane at their median depth", ge=3)
    inlier_threshold: float = param(0.03, "RANSAC inlier distance as a fraction of the median depth", gt=0)
    min_inlier_ratio: float = param(0.3, "a fit with a smaller share of inliers is degenerate", ge=0, le=1)
    iterations: int = param(300, "RANSAC samples", ge=1)
    max_tilt_deg: float = param(75.0, "a plane tilted more than this from facing the camera is degenerate", gt=0, le=90)
    seed: int = param(0, "random seed of RANSAC")
    background: BackgroundChoice = param("auto", BACKGROUND_HELP)
    photo_max_size: int = param(1600, "the photos the renderer blends are downscaled to at most this many pixels on their longest side", ge=64)


def fit_plane_lsq(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane through (N>=3, 3) points: unit normal n and offset d, n.X + d = 0."""
    c = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - c, full_matrices=False)
    n = vt[-1]
    return n, float(-n @ c)


def ransac_plane(points: np.ndarray, threshold: float, iterations: int, rng: np.random.Generator):
    """Best plane by inlier count over `iterations` 3-point samples, refined by least
    squares on its inliers. Returns (n, d, inlier mask) or None when every sample is degenerate."""
    best, best_count = None, -1
    n_pts = len(points)
    for _ in range(iterations):
        a, b, c = points[rng.choice(n_pts, 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        d = -n @ a
        count = int(np.count_nonzero(np.abs(points @ n + d) < threshold))
        if count > best_count:
            best, best_count = (n, d), count
    if best is None:
        return None
    n, d = best
    inliers = np.abs(points @ n + d) < threshold
    if inliers.sum() >= 3:
        n, d = fit_plane_lsq(points[inliers])
        inliers = np.abs(points @ n + d) < threshold
    return n, d, inliers


def fronto_plane(camera: Camera, depth: float) -> tuple[np.ndarray, float]:
    """The plane facing `camera` at z-depth `depth`: n = -forward, through C + depth * forward."""
    n = -camera.forward
    p = camera.center + depth * camera.forward
    return n, float(-n @ p)


def plane_for_view(camera: Camera, pts: np.ndarray, p: PlanarParams, rng: np.random.Generator) -> dict:
    _, z = camera.project(pts.reshape(-1, 3))
    pts, z = pts.reshape(-1, 3)[z > 0], z[z > 0]
    median_depth = float(np.median(z)) if len(z) else 1.0
    result = {"points": int(len(pts)), "inliers": 0}
    fit = None
    if len(pts) >= p.min_points:
        fit = ransac_plane(pts, p.inlier_threshold * median_depth, p.iterations, rng)
    if fit is not None:
        n, d, inliers = fit
        if n @ camera.center + d < 0:
            n, d = -n, -d
        tilt = np.degrees(np.arccos(np.clip(-n @ camera.forward, -1, 1)))
        if inliers.mean() >= p.min_inlier_ratio and tilt <= p.max_tilt_deg and n @ camera.center + d > 1e-9:
            return {**result, "normal": n.tolist(), "offset": float(d), "kind": "fit", "inliers": int(inliers.sum())}
    n, d = fronto_plane(camera, median_depth)
    return {**result, "normal": n.tolist(), "offset": d, "kind": "fronto"}


def run(ctx: StageContext) -> dict:
    p: PlanarParams = ctx.params
    sfm = read_sfm(ctx.inputs["sfm"])
    train = set(read_split(ctx.inputs["split"]).train)
    cams = [c for c in sfm.cameras if c.name in train]
    xyz, _, _ = sfm.points
    vis = sfm.visibility
    rng = np.random.default_rng(p.seed)
    views = []
    for cam in ctx.progress.track(cams, "fitting planes"):
        views.append({"name": cam.name, **plane_for_view(cam, xyz[vis.get(cam.name, np.zeros(0, int))], p, rng)})
    (ctx.out / "planes.json").write_text(json.dumps({"views": views}, indent=1))
    fitted = sum(v["kind"] == "fit" for v in views)
    ctx.info(f"{fitted} fitted planes, {len(views) - fitted} fronto-parallel")
    return {"views": len(views), "fitted": fitted}


STAGE = Stage(
    name="planar",
    version="1",
    params=PlanarParams,
    needs=("sfm", "split"),
    run=run,
    summary="a robust plane per training photo (Photo Tourism)",
    exports=(("planes.json", "planes.json"),),
)


def read_planes(artifact: Artifact) -> list[dict]:
    """planes.json's views: {"name", "normal" (3,), "offset", "kind", "points", "inliers"}."""
    return json.loads(artifact.file("planes.json").read_text())["views"]
