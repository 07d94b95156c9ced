"""Nearby photos that look different where the model says they see the same surface.

A scene that looks alike from several sides (a box with one print on opposite faces, a
can, a symmetric building) can register with every photo placed and a low reprojection
error, and be wrong: photos of one side are put on the other, where their matches fit as
well. Counting matches cannot tell: on the object sample the wrong model explains more
verified matches than the true cameras do (DESIGN-NOTES.md, "Look-alike sides"). What
gives it away is what does not look alike (the box's top): a surface point one photo
observes, projected into a photo the model places near it, must land on the same texture;
where one of the two is on the wrong side it lands on different texture.

For each photo `a` and its nearest photos `b` by viewing direction: the model points `a`
observes and `b` does not, projected into `b` where `b` itself observes a surface at that
depth (so neither occluded nor off the object), are compared as grey patches: a's patch
around the point, carried into `b` through the plane of the model points around it (so
that a slanted surface seen from two directions compares like with like), by normalized
cross-correlation, the best over a one-pixel shift. A pair disagrees at the share of those
points whose patches do not correlate, counted both ways.

Conventions: COLMAP's pixel coordinates (pixel corners at integers, as in its keypoints
and `Camera.img_from_cam`); R, t world-to-camera; depths along the camera's +z.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import cv2
import numpy as np

from ...io.images import working_scale


class Projection(Protocol):
    def img_from_cam(self, xyz: np.ndarray) -> np.ndarray:
        """(N, 3) camera coordinates, z > 0 -> (N, 2) pixels (COLMAP convention)."""

    def cam_from_img(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) pixels -> (N, 2) normalized camera coordinates (x / z, y / z)."""


@dataclass(frozen=True)
class LookAlikeOptions:
    """
    max_angle_deg: photos whose viewing directions differ by more are not compared (their
        patches differ by lighting and visibility, not only perspective).
    neighbors: each photo is compared with at most this many others, the nearest in
        viewing direction.
    working_size: photos are compared downscaled to at most this longest side, px.
    patch_radius: patches of (2 r + 1)^2 pixels at the working size.
    min_texture: grey levels (0-255); patches flatter than this standard deviation are
        skipped (a plain background correlates with anything).
    min_correlation: patches correlating less than this disagree.
    depth_tolerance: `b` sees the same surface where one of its own points within
        near_px lies within this share of the projected point's depth; one nearer by
        three times it occludes the point.
    near_px: at the working size.
    plane_points: each patch is warped through a plane fitted to this many model points
        around its point.
    max_points: at most this many points are compared each way (an even subset).
    min_points: pairs with fewer compared points are not judged.
    max_disagreement: pairs where more than this share of the points disagree conflict
        (BENCHMARKS.md, "Look-alike check", has the shares on right and wrong models).
    """

    max_angle_deg: float = 50.0
    neighbors: int = 12
    working_size: int = 1024
    patch_radius: int = 4
    min_texture: float = 4.0
    min_correlation: float = 0.3
    depth_tolerance: float = 0.03
    near_px: float = 8.0
    plane_points: int = 10
    max_points: int = 200
    min_points: int = 20
    max_disagreement: float = 0.3


@dataclass
class View:
    """One registered photo. R (3, 3), t (3,) world-to-camera; camera: its projection;
    point_ids (M,) the model points it observes, xy (M, 2) where (COLMAP pixels of the
    photo); image: (H, W) uint8 grey at `scale` times the photo's size."""

    name: str
    R: np.ndarray
    t: np.ndarray
    camera: Projection
    width: int
    height: int
    point_ids: np.ndarray
    xy: np.ndarray
    image: np.ndarray | None = None
    scale: float = 1.0

    @property
    def direction(self) -> np.ndarray:
        return self.R[2]


@dataclass(frozen=True)
class PairCheck:
    """Two photos compared: points compared (both ways), the share that disagree."""

    a: str
    b: str
    angle_deg: float
    points: int
    disagreement: float

    def to_json(self) -> dict:
        return {"photos": [self.a, self.b], "angle_deg": round(self.angle_deg, 1), "points": self.points, "disagreement": round(self.disagreement, 3)}


@dataclass
class LookAlikeCheck:
    """The outcome: every pair judged, and those that conflict (most disagreeing first).
    mend: what the sfm stage did about conflicts (sides.py; stage._mend_sides), if it tried."""

    pairs: list[PairCheck] = field(default_factory=list)
    options: LookAlikeOptions = field(default_factory=LookAlikeOptions)
    mend: dict | None = None

    @property
    def conflicts(self) -> list[PairCheck]:
        bad = [p for p in self.pairs if p.disagreement > self.options.max_disagreement]
        return sorted(bad, key=lambda p: -p.disagreement)

    def to_json(self) -> dict:
        return {
            "pairs_checked": len(self.pairs),
            "max_disagreement": round(max((p.disagreement for p in self.pairs), default=0.0), 3),
            "conflicts": [p.to_json() for p in self.conflicts],
            **({"mend": self.mend} if self.mend is not None else {}),
        }


def _ncc(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N,) normalized cross-correlation of (N, K) patches."""
    p = p - p.mean(1, keepdims=True)
    q = q - q.mean(1, keepdims=True)
    return (p * q).sum(1) / (np.sqrt((p * p).sum(1) * (q * q).sum(1)) + 1e-6)


def _sees_surface(uv: np.ndarray, depth: np.ndarray, b: View, b_depths: np.ndarray, opts: LookAlikeOptions) -> np.ndarray:
    """(N,) whether `b` observes a surface at `depth` (N,) around pixels `uv` (N, 2) of its
    photo, with nothing of its own in front."""
    from scipy.spatial import cKDTree

    if len(b.xy) == 0:
        return np.zeros(len(uv), bool)
    dist, idx = cKDTree(b.xy).query(uv, k=8, distance_upper_bound=opts.near_px / b.scale)
    found = np.isfinite(dist)
    ratio = np.where(found, b_depths[np.minimum(idx, len(b.xy) - 1)], np.nan) / depth[:, None]
    same = found & (np.abs(ratio - 1) < opts.depth_tolerance)
    nearer = found & (ratio < 1 - 3 * opts.depth_tolerance)
    return same.any(1) & ~nearer.any(1)


def local_planes(xyz: np.ndarray, centres: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) unit normals and (N,) offsets (n . X = d) of planes fitted to the k points
    of `xyz` (M, 3) nearest each of `centres` (N, 3), through the centre."""
    from scipy.spatial import cKDTree

    k = min(k, len(xyz))
    _, idx = cKDTree(xyz).query(centres, k=k)
    nb = xyz[idx.reshape(len(centres), k)]
    nb = nb - nb.mean(axis=1, keepdims=True)
    normals = np.linalg.svd(nb, full_matrices=False)[2][:, -1]
    return normals, np.einsum("ij,ij->i", normals, centres)


def _warped_patches(a: View, b: View, xy_a: np.ndarray, normals: np.ndarray, offsets: np.ndarray, r: int):
    """a's (N, P) grey patches around xy_a (N, 2) (COLMAP pixels of a's photo), and where
    each of their pixels lands in b when carried through its point's plane (normals (N, 3),
    offsets (N,)): (N, P, 2) cv2 pixels at b's working size, far outside b's image for
    pixels whose plane point is behind b."""
    from ...io.images import sample_bilinear

    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    grid = np.stack([dx.ravel(), dy.ravel()], axis=1).astype(float)  # (P, 2) working pixels
    cv_a = xy_a[:, None, :] * a.scale - 0.5 + grid[None]  # (N, P, 2)
    n, p = cv_a.shape[:2]
    rays = np.asarray(a.camera.cam_from_img(((cv_a + 0.5) / a.scale).reshape(-1, 2)), float).reshape(n, p, 2)
    rays_w = np.concatenate([rays, np.ones((n, p, 1))], axis=2) @ a.R  # world directions
    centre = -a.R.T @ a.t
    denom = np.einsum("ik,ijk->ij", normals, rays_w)
    depth = (offsets - normals @ centre)[:, None] / np.where(np.abs(denom) < 1e-9, 1e-9, denom)
    X = centre + rays_w * depth[..., None]
    cam_b = X.reshape(-1, 3) @ b.R.T + b.t
    ahead = cam_b[:, 2] > 1e-9
    uv_b = np.full((n * p, 2), -1e9)
    if ahead.any():
        uv_b[ahead] = np.asarray(b.camera.img_from_cam(cam_b[ahead]), float).reshape(-1, 2) * b.scale - 0.5
    uv_b = uv_b.reshape(n, p, 2)
    pa = sample_bilinear(a.image.astype(np.float32), cv_a[..., 0].ravel(), cv_a[..., 1].ravel()).reshape(n, p)
    return pa, uv_b


def compare_one_way(a: View, b: View, xyz: np.ndarray, opts: LookAlikeOptions) -> tuple[int, int]:
    """(points compared, points disagreeing) for the points `a` observes and `b` does
    not, seen from `b`. xyz: (P, 3) model points indexed by point id."""
    only = ~np.isin(a.point_ids, b.point_ids)
    if not only.any() or len(a.point_ids) < 4:
        return 0, 0
    cam = xyz[a.point_ids[only]] @ b.R.T + b.t
    front = cam[:, 2] > 1e-9
    uv = np.full((len(cam), 2), -1e9)
    if front.any():
        uv[front] = np.asarray(b.camera.img_from_cam(cam[front]), float).reshape(-1, 2)
    ok = front & (uv[:, 0] >= 0) & (uv[:, 0] < b.width) & (uv[:, 1] >= 0) & (uv[:, 1] < b.height)
    if not ok.any():
        return 0, 0
    b_depths = (xyz[b.point_ids] @ b.R.T + b.t)[:, 2]
    ok[ok] = _sees_surface(uv[ok], cam[ok, 2], b, b_depths, opts)
    if not ok.any():
        return 0, 0
    if ok.sum() > opts.max_points:  # an even subset: a share, not a count, is judged
        chosen = np.flatnonzero(ok)[np.linspace(0, ok.sum() - 1, opts.max_points).astype(int)]
        ok[:] = False
        ok[chosen] = True
    # Each patch is carried from a to b through the plane of the model points around its
    # point, so that a slanted surface seen from two directions compares like with like.
    centres = xyz[a.point_ids[only][ok]]
    normals, offsets = local_planes(xyz[a.point_ids], centres, opts.plane_points)
    return disagreements(a, b, a.xy[only][ok], normals, offsets, opts)


def disagreements(a: View, b: View, xy_a: np.ndarray, normals: np.ndarray, offsets: np.ndarray, opts: LookAlikeOptions) -> tuple[int, int]:
    """(patches compared, patches that disagree): a's patches around xy_a (N, 2) (COLMAP
    pixels of a's photo) carried into b through their points' planes (normals (N, 3),
    offsets (N,)), those inside b and textured, correlated with b's photo."""
    pa, uv_b = _warped_patches(a, b, xy_a, normals, offsets, opts.patch_radius)
    h, w = b.image.shape
    inside = np.all((uv_b[..., 0] >= 1) & (uv_b[..., 0] < w - 2) & (uv_b[..., 1] >= 1) & (uv_b[..., 1] < h - 2), axis=1)
    keep = inside & (pa.std(1) > opts.min_texture)
    if not keep.any():
        return 0, 0
    return int(keep.sum()), int((_best_correlation(pa[keep], uv_b[keep], b, opts) < opts.min_correlation).sum())


def _best_correlation(pa: np.ndarray, uv_b: np.ndarray, b: View, opts: LookAlikeOptions) -> np.ndarray:
    """(N,) the best normalized cross-correlation of a's patches pa (N, P) with b's photo
    sampled at uv_b (N, P, 2) (cv2 pixels at b's working size), over one-pixel shifts."""
    from ...io.images import sample_bilinear

    image_b = b.image.astype(np.float32)
    best = np.full(len(pa), -1.0)
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            pb = sample_bilinear(image_b, (uv_b[..., 0] + dx).ravel(), (uv_b[..., 1] + dy).ravel()).reshape(pa.shape)
            # A flat patch in b (blur, glare) says nothing either way: counted as agreeing,
            # so that only texture that differs raises the share.
            flat = pb.std(1) <= opts.min_texture
            best = np.maximum(best, np.where(flat, 1.0, _ncc(pa, pb)))
    return best


def check_views(views: list[View], xyz: np.ndarray, opts: LookAlikeOptions = LookAlikeOptions()) -> LookAlikeCheck:
    """Compare each view with its nearest neighbours by viewing direction (views carry
    their images)."""
    return LookAlikeCheck(compare_nearby(views, lambda a, b: compare_one_way(a, b, xyz, opts), opts), opts)


def nearby_pairs(views: list[View], opts: LookAlikeOptions) -> list[tuple[int, int, float]]:
    """(i, j, angle in degrees), i < j: each view with its `neighbors` nearest others by
    viewing direction, those within max_angle_deg."""
    if len(views) < 2:
        return []
    dirs = np.array([v.direction for v in views])
    angles = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1.0, 1.0)))
    seen: set[tuple[int, int]] = set()
    for i in range(len(views)):
        order = [j for j in np.argsort(angles[i]) if j != i and angles[i, j] <= opts.max_angle_deg]
        seen.update((min(i, j), max(i, j)) for j in order[: opts.neighbors])
    return [(i, j, float(angles[i, j])) for i, j in sorted(seen)]


def compare_nearby(views: list[View], one_way: Callable[[View, View], tuple[int, int]], opts: LookAlikeOptions) -> list[PairCheck]:
    """Each nearby pair (nearby_pairs) compared both ways by one_way(a, b) -> (points
    compared, points disagreeing); the pairs with at least min_points compared."""
    out = []
    for i, j, angle in nearby_pairs(views, opts):
        n1, bad1 = one_way(views[i], views[j])
        n2, bad2 = one_way(views[j], views[i])
        if n1 + n2 >= opts.min_points:
            out.append(PairCheck(views[i].name, views[j].name, angle, n1 + n2, (bad1 + bad2) / (n1 + n2)))
    return out


def read_grey(path, working_size: int) -> tuple[np.ndarray, float]:
    """(H, W) uint8 grey photo downscaled to at most `working_size` on its longest side,
    and the scale applied."""
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(f"cannot read image {path}")
    scale = working_scale(image.shape[1], image.shape[0], 1.0, working_size)
    if scale < 1.0:
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return image, scale


def views_of_reconstruction(rec, image_path: Callable[[str], object], opts: LookAlikeOptions) -> tuple[list[View], np.ndarray]:
    """The registered images of a pycolmap Reconstruction as Views (sorted by name, their
    photos read from image_path(name) at the working size), and (P, 3) the model points
    indexed by point id (rows of ids the model lacks are 0)."""
    ids = list(rec.points3D.keys())
    xyz = np.zeros((max(ids, default=0) + 1, 3))
    if ids:
        xyz[ids] = np.array([rec.points3D[p].xyz for p in ids])
    views = []
    for im in sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name):
        obs = [(p.point3D_id, p.xy) for p in im.points2D if p.has_point3D()]
        pose = im.cam_from_world()
        cam = rec.cameras[im.camera_id]
        image, scale = read_grey(image_path(im.name), opts.working_size)
        views.append(
            View(
                im.name, pose.rotation.matrix(), np.asarray(pose.translation, float), cam, cam.width, cam.height,
                np.array([o[0] for o in obs], int), np.array([o[1] for o in obs], float).reshape(-1, 2), image, scale,
            )
        )
    return views, xyz
