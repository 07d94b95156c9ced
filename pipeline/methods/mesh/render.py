"""Rendering the fused mesh: view-dependent texture mapping or its vertex colours.

``blend = "ulr"`` (default): per pixel of the novel camera, the mesh surface point (Open3D
RaycastingScene) is projected into the source photos nearest the camera; a photo counts
only where that point is visible to it (its own ray-cast depth of the mesh agrees within
`VISIBILITY_TOL`) and inside its frame. Weights are the unstructured lumigraph's (Buehler
et al. 2001): penalty = angle between the novel and source rays + a resolution term
(source farther from the point than the novel camera), w = (1 - p / p_(k+1)) / p for the k
smallest penalties, times a fade to zero near each photo's border, normalized. Because the
threshold is the (k+1)-th penalty, a photo's weight reaches zero before it leaves the set:
weights change continuously along a path. Pixels no photo sees get the vertex colours.
With `backdrop` (a mesh-stage parameter, on by default), pixels whose ray misses the mesh
are blended the same way at the ray's exit from a sphere just beyond the mesh and the
photos (about the mesh's centroid, BACKGROUND_MARGIN x the radius that holds 99 % of its
vertices and every photo's centre), where the mesh does not hide that point from a photo:
parts of the scene too far or too plain for the depth maps (a far wall, a door) then show
the photos as a distant backdrop, as Photo Tourism's and the unstructured lumigraph's far
proxies do, instead of background.

``blend = "baked"``: the mesh stage's baked texture on its UV-atlas copy of the mesh
(view-independent); artifacts without one show the vertex colours.
"""

from __future__ import annotations

import numpy as np

from ...geometry.camera import Camera
from ...geometry.raycast import cast_rays, raycasting_scene
from ...io.images import sample_bilinear
from ...render import BACKGROUND, RenderResult, view_costs

VISIBILITY_TOL = 0.01  # relative depth agreement for a source to see a surface point
FEATHER_FRACTION = 0.06  # border fade, share of the smaller image side
CANDIDATES = 6  # source photos considered per frame (nearest in view direction and position)
BACKGROUND_MARGIN = 1.2  # backdrop sphere radius over the radius holding the mesh (99 %) and the photos


class MeshRenderer:
    """A triangle mesh rendered by ray casting: vertices (V, 3), faces (F, 3), colors (V, 3)
    in [0, 1]; with blend "ulr", `sources` [(camera, (H, W, 3) float32 photo)] are blended
    view-dependently; with uvs (V, 2) and texture (S, S, 3) float32, the baked texture is
    shown instead. radius: the scene radius (scene units) that scales camera distances."""

    def __init__(self, vertices, faces, colors, blend: str = "ulr", sources=None, radius: float = 1.0, k: int = 4,
                 uvs=None, texture=None, backdrop: bool = False, background=BACKGROUND):
        self.backdrop = backdrop and blend == "ulr" and len(vertices) > 0 and bool(sources)
        self._without: str | None = None  # a source left out of the blend (render_without)
        self.background = np.asarray(background, np.float32)
        self.faces = faces.astype(np.int64)
        self.colors = colors.astype(np.float32)
        self.blend = blend
        self.k = k
        self.uvs = None if uvs is None else uvs.astype(np.float32)  # (V, 2) atlas coordinates
        self.texture = texture  # (S, S, 3) float32, glTF convention (uv (0, 0) bottom-left)
        self.radius = radius
        self.scene = raycasting_scene(vertices, faces)
        self.source_cameras: list[Camera] = [cam for cam, _ in sources or []]
        self._stack_sources(sources or [])
        if self.backdrop:
            self.backdrop_center = np.asarray(vertices, np.float64).mean(axis=0)
            r99 = np.percentile(np.linalg.norm(vertices - self.backdrop_center, axis=1), 99)
            r_cams = max(np.linalg.norm(c.center - self.backdrop_center) for c in self.source_cameras)
            self.backdrop_radius = float(BACKGROUND_MARGIN * max(r99, r_cams))

    def _stack_sources(self, sources) -> None:
        """The source photos and their ray-cast depth of the mesh as the stacked arrays of
        ulr_kernel.py (photos of different sizes padded to the largest; kept
        only there, not also per photo)."""
        cams = self.source_cameras
        S = len(cams)
        hmax = max((c.height for c in cams), default=1)
        wmax = max((c.width for c in cams), default=1)
        self._images = np.zeros((S, hmax, wmax, 3), np.float32)
        self._depths = np.full((S, hmax, wmax), np.inf, np.float32)
        for i, (cam, img) in enumerate(sources):
            self._images[i, : cam.height, : cam.width] = img
            self._depths[i, : cam.height, : cam.width] = self._cast(cam)[0].reshape(cam.height, cam.width)
        self._Rs = np.array([c.R for c in cams], np.float32).reshape(S, 3, 3)
        self._ts = np.array([c.t for c in cams], np.float32).reshape(S, 3)
        self._Ks = np.array([c.K for c in cams], np.float32).reshape(S, 3, 3)
        self._centers = np.array([c.center for c in cams], np.float32).reshape(S, 3)
        self._sizes = np.array([(c.width, c.height) for c in cams], np.int64).reshape(S, 2)

    def _cast(self, camera: Camera):
        return cast_rays(self.scene, camera)

    def _candidates(self, camera: Camera) -> list[int]:
        costs = view_costs(self.source_cameras, camera, self.radius)
        if self._without is not None:
            costs = np.where([c.name == self._without for c in self.source_cameras], np.inf, costs)
        return [int(i) for i in np.argsort(costs)[:CANDIDATES] if np.isfinite(costs[i])]

    def render_without(self, camera: Camera, name: str | None) -> RenderResult:
        """The render with the source photo called `name` left out of the blend (a
        leave-one-out check of how well the other photos explain a training view)."""
        self._without = name
        try:
            return self.render(camera)
        finally:
            self._without = None

    def render(self, camera: Camera) -> RenderResult:
        H, W = camera.height, camera.width
        t, prim, uv, dirs = self._cast(camera)
        ok = np.isfinite(t)
        rgb = np.broadcast_to(self.background, (H * W, 3)).copy()
        if ok.any():
            tri = self.faces[prim[ok]]
            w1, w2 = uv[ok, 0:1], uv[ok, 1:2]
            if self.texture is not None:
                st = (1 - w1 - w2) * self.uvs[tri[:, 0]] + w1 * self.uvs[tri[:, 1]] + w2 * self.uvs[tri[:, 2]]
                size = self.texture.shape[0]
                rgb[ok] = sample_bilinear(self.texture, st[:, 0] * size - 0.5, (1 - st[:, 1]) * size - 0.5)
            else:
                rgb[ok] = (1 - w1 - w2) * self.colors[tri[:, 0]] + w1 * self.colors[tri[:, 1]] + w2 * self.colors[tri[:, 2]]
            if self.blend == "ulr" and self.source_cameras:
                pts = camera.center + dirs[ok] * t[ok, None]
                blended, covered = self._ulr(camera, pts)
                idx = np.flatnonzero(ok)
                rgb[idx[covered]] = blended[covered]
        depth = np.where(ok, t, 0.0)
        filled = ok.copy()
        if self.backdrop and not ok.all():
            miss = np.flatnonzero(~ok)
            t_bg = self._backdrop_exit(camera.center, dirs[miss])
            hit = np.isfinite(t_bg)
            pts = camera.center + dirs[miss[hit]] * t_bg[hit, None]
            blended, covered = self._ulr(camera, pts, beyond_mesh=True)
            idx = miss[hit][covered]
            rgb[idx], depth[idx], filled[idx] = blended[covered], t_bg[hit][covered], True
        return RenderResult(rgb.reshape(H, W, 3).astype(np.float32), filled.reshape(H, W).astype(np.float32),
                            depth.astype(np.float32).reshape(H, W))

    def _backdrop_exit(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """(N,) ray parameter where origin + t * dirs leaves the backdrop sphere (the far
        root), inf where the ray misses it or leaves it behind the origin."""
        oc = origin - self.backdrop_center
        a = np.einsum("ij,ij->i", dirs, dirs)
        b = 2.0 * dirs @ oc
        c = oc @ oc - self.backdrop_radius**2
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore"):
            t = (-b + np.sqrt(disc)) / (2 * a)
        return np.where((disc >= 0) & (t > 0), t, np.inf)

    def _ulr(self, camera: Camera, pts: np.ndarray, beyond_mesh: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) surface points (backdrop points with beyond_mesh) -> (N, 3) blended
        colours and (N,) bool: some photo sees it."""
        from .ulr_kernel import ulr_blend

        cands = np.asarray(self._candidates(camera), np.int64)
        return ulr_blend(
            np.ascontiguousarray(pts, np.float32), camera.center.astype(np.float32), cands,
            self._Rs, self._ts, self._Ks, self._centers, self._sizes, self._images, self._depths,
            min(self.k, len(cands)), VISIBILITY_TOL, FEATHER_FRACTION, beyond_mesh,
        )
