"""Which side of a look-alike scene each photo is on, and the matches across the sides.

A scene that looks alike from several sides (a box with one print on opposite faces) can
map with part of the photos on the wrong side (look_alike.py warns). To put them back,
each photo's side is chosen from how nearby photos compare, and the verified pairs that
contradict the sides are dropped from the database before it is mapped again.

The comparison differs from the look-alike check's in one way: it is made at every model
point that both photos face and see unoccluded, not only at points one of them observes.
A photo on the wrong side observes little of what tells the sides apart (the box's top,
seen obliquely from low down, does not match across the sides, so it is not triangulated
for that photo), while the points other photos triangulated there are in its view all the
same. Points both photos observe are left out: they are matches, alike by construction.
Right pairs of the object sample disagree at up to 0.05, pairs across the sides at 0.18
and more; on real captures with lighting changes, specular and thin structure right pairs
reach 0.16 (Kermit) and 0.39 (the beer video) (BENCHMARKS.md, "Look-alike check"), which
is why this comparison chooses sides only once the check has found conflicts, and why a
model mapped again is kept only when the check finds fewer conflicts in it and this
comparison fewer photos apart (stage._mend_sides).

A side is 0 or 1 per photo; 0 is the side most photos are on. Conventions as in
look_alike.py (COLMAP pixels, world-to-camera R, t).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Container

import numpy as np

from pipeline.geometry.epipolar import essential_matrix, sampson_distance

from .look_alike import LookAlikeOptions, PairCheck, View, compare_nearby, disagreements, local_planes


@dataclass(frozen=True)
class SideOptions:
    """
    same_side_below: pairs disagreeing at a smaller share are taken to be on one side,
        those above it on opposite sides (weighted by how far, and by points compared).
    max_angle_deg: only photos whose viewing directions differ by at most this are
        compared (narrower than the check's: on real photos wider pairs disagree through
        lighting and relief, while the photos a fold puts together lie close).
    facing: a point is seen from a camera whose ray meets its surface at more than this
        cosine (about 84 deg from the normal at most).
    occlusion_px: a point is hidden where a model point within this radius (working-size
        pixels) is nearer by more than three depth tolerances (LookAlikeOptions).
    max_points: at most this many points compared each way (an even subset).
    explained_px: a verified pair is explained by the model where its inlier matches lie
        within this median Sampson distance (pixels) of the model's epipolar geometry.
    """

    same_side_below: float = 0.12
    max_angle_deg: float = 30.0
    facing: float = 0.1
    occlusion_px: float = 6.0
    max_points: int = 300
    explained_px: float = 3.0


@dataclass(frozen=True)
class Surface:
    """The model's points as surface samples: xyz (P, 3) indexed like the views' point
    ids, normals (P, 3) unit, turned towards the cameras that observe each point, offsets
    (P,) (n . X = d), observers (V, P) whether view v observes point p, observed (P,)
    whether any view does."""

    xyz: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray
    observers: np.ndarray
    observed: np.ndarray


def model_surface(views: list[View], xyz: np.ndarray, plane_points: int) -> Surface:
    """Each observed point's plane, fitted to its `plane_points` nearest observed points
    and turned towards the mean centre of the views observing it."""
    observers = np.zeros((len(views), len(xyz)), bool)
    for i, v in enumerate(views):
        observers[i, v.point_ids] = True
    centres = np.array([-v.R.T @ v.t for v in views]).reshape(-1, 3)
    count = observers.sum(axis=0)
    toward = observers.T.astype(float) @ centres  # (P, 3) sum of the observing centres
    observed = count > 0
    normals = np.zeros_like(xyz)
    offsets = np.zeros(len(xyz))
    if observed.sum() >= 3:
        n, d = local_planes(xyz[observed], xyz[observed], plane_points)
        side = np.sign(np.einsum("ij,ij->i", n, toward[observed] / count[observed, None] - xyz[observed]))
        side[side == 0] = 1.0
        normals[observed], offsets[observed] = n * side[:, None], d * side
    return Surface(xyz, normals, offsets, observers, observed)


def visible_points(v: View, surface: Surface, opts: SideOptions, depth_tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """(P,) whether each observed point is in v's photo, faces v's camera and has no point
    nearer in front of it; (P, 2) its COLMAP pixels in v's photo."""
    from scipy.spatial import cKDTree

    cam = surface.xyz @ v.R.T + v.t
    uv = np.full((len(cam), 2), -1e9)
    ahead = surface.observed & (cam[:, 2] > 1e-9)
    if ahead.any():
        uv[ahead] = np.asarray(v.camera.img_from_cam(cam[ahead]), float).reshape(-1, 2)
    ray = -v.R.T @ v.t - surface.xyz
    facing = np.einsum("ij,ij->i", surface.normals, ray) > opts.facing * np.linalg.norm(ray, axis=1)
    ok = ahead & facing & (uv[:, 0] >= 0) & (uv[:, 0] < v.width) & (uv[:, 1] >= 0) & (uv[:, 1] < v.height)
    idx = np.flatnonzero(ok)
    if len(idx) > 1:
        px = uv[idx] * v.scale
        dist, nb = cKDTree(px).query(px, k=min(32, len(idx)), distance_upper_bound=opts.occlusion_px)
        z = cam[idx, 2]
        near = np.isfinite(dist)
        z_nb = np.where(near, z[np.minimum(nb, len(idx) - 1)], np.inf)
        ok[idx] = ~(z_nb < z[:, None] * (1 - 3 * depth_tolerance)).any(axis=1)
    return ok, uv


def side_pairs(views: list[View], xyz: np.ndarray, look: LookAlikeOptions = LookAlikeOptions(), opts: SideOptions = SideOptions()) -> list[PairCheck]:
    """Nearby pairs (as the look-alike check chooses them, within opts.max_angle_deg)
    compared at the points both photos see and not both observe: the share of those that
    disagree."""
    look = replace(look, max_angle_deg=min(look.max_angle_deg, opts.max_angle_deg))
    surface = model_surface(views, xyz, look.plane_points)
    seen = {v.name: visible_points(v, surface, opts, look.depth_tolerance) for v in views}
    observed = {v.name: surface.observers[i] for i, v in enumerate(views)}

    def one_way(a: View, b: View) -> tuple[int, int]:
        both = seen[a.name][0] & seen[b.name][0] & ~(observed[a.name] & observed[b.name])
        chosen = np.flatnonzero(both)
        if len(chosen) < 4:
            return 0, 0
        if len(chosen) > opts.max_points:  # an even subset: a share, not a count, is judged
            chosen = chosen[np.linspace(0, len(chosen) - 1, opts.max_points).astype(int)]
        return disagreements(a, b, seen[a.name][1][chosen], surface.normals[chosen], surface.offsets[chosen], look)

    return compare_nearby(views, one_way, look)


def choose_sides(names: list[str], pairs: list[PairCheck], same_side_below: float, seed: int = 0) -> dict[str, int]:
    """A side (0 or 1) per photo that keeps pairs under `same_side_below` on one side and
    pairs over it across: the sides maximizing the sum over pairs of points x (threshold -
    share) where they share a side and points x (share - threshold) where they do not.
    Started from the sides the strongest pairs decide (a maximum spanning tree, exact
    where the pairs agree with each other) and from random sides, each improved by moving
    single photos. Photos in no pair stay on side 0; side 0 holds most photos."""
    index = {n: i for i, n in enumerate(names)}
    weights = np.zeros((len(names), len(names)))  # > 0: the pair wants one side
    for p in pairs:
        i, j = index[p.a], index[p.b]
        weights[i, j] = weights[j, i] = p.points * (same_side_below - p.disagreement)
    if not weights.any():
        return {n: 0 for n in names}
    rng = np.random.default_rng(seed)
    best, best_sides = -np.inf, np.zeros(len(names), int)
    starts = [_spanning_tree_sides(weights)] + [rng.integers(0, 2, len(names)) for _ in range(20)]
    for sides in starts:
        signs = 1 - 2 * sides
        gain = -signs * (weights @ signs)  # > 0 where moving that photo raises the score
        while gain.max() > 1e-9:
            k = int(np.argmax(gain))
            signs[k] = -signs[k]
            gain = -signs * (weights @ signs)
        score = signs @ weights @ signs
        if score > best + 1e-9:
            best, best_sides = score, (1 - signs) // 2
    if best_sides.sum() * 2 > len(names):
        best_sides = 1 - best_sides
    return {n: int(best_sides[index[n]]) for n in names}


def _spanning_tree_sides(weights: np.ndarray) -> np.ndarray:
    """(N,) sides decided along a maximum spanning tree of |weights| (N, N): each photo
    takes its tree neighbour's side where their weight is positive, the other where it is
    negative (Prim's order, one tree per connected part)."""
    import heapq

    n = len(weights)
    sides = np.full(n, -1)
    for root in range(n):
        if sides[root] >= 0:
            continue
        sides[root] = 0
        heap = [(-abs(weights[root, j]), root, j) for j in np.flatnonzero(weights[root])]
        heapq.heapify(heap)
        while heap:
            _, i, j = heapq.heappop(heap)
            if sides[j] >= 0:
                continue
            sides[j] = sides[i] if weights[i, j] > 0 else 1 - sides[i]
            for k in np.flatnonzero(weights[j]):
                if sides[k] < 0:
                    heapq.heappush(heap, (-abs(weights[j, k]), j, int(k)))
    return sides


def pairs_across_sides(rec, db: Path, sides: dict[str, int], explained_px: float) -> list[tuple[int, int]]:
    """The database's verified pairs (image id pairs) that contradict `sides`: those the
    model explains between photos on different sides (matched across the symmetry), and
    those it does not explain between photos on one side."""
    images = {im.name: im for im in rec.images.values() if im.has_pose}
    out = []
    for i, j, a, b, xa, xb in verified_matches(db, images):
        explained = median_sampson_px(rec, images[a], images[b], xa, xb) <= explained_px
        if explained != (sides[a] == sides[b]):
            out.append((i, j))
    return out


def verified_matches(db: Path, names: Container[str], pairs: Container[tuple[str, str]] | None = None):
    """(image id i, image id j, name i, name j, xa (N, 2), xb (N, 2)) for each verified
    pair of the database with inlier matches between two photos in `names` (and, where
    `pairs` is given, among those name pairs, in either order): the matched keypoints in
    COLMAP pixels. Keypoints are read only for the photos of the pairs yielded."""
    import pycolmap

    database = pycolmap.Database.open(str(db))
    try:
        name_of = {im.image_id: im.name for im in database.read_all_images()}
        pair_ids, geometries = database.read_two_view_geometries()
        keypoints: dict[int, np.ndarray] = {}
        for pair_id, geometry in zip(pair_ids, geometries):
            matches = geometry.inlier_matches
            i, j = pycolmap.pair_id_to_image_pair(int(pair_id))
            if len(matches) == 0 or name_of[i] not in names or name_of[j] not in names:
                continue
            if pairs is not None and (name_of[i], name_of[j]) not in pairs and (name_of[j], name_of[i]) not in pairs:
                continue
            for k in (i, j):
                if k not in keypoints:
                    keypoints[k] = database.read_keypoints(k)[:, :2]
            yield i, j, name_of[i], name_of[j], keypoints[i][matches[:, 0]], keypoints[j][matches[:, 1]]
    finally:
        database.close()


def median_sampson_px(rec, a, b, xa: np.ndarray, xb: np.ndarray) -> float:
    """Median Sampson distance, in pixels, of matches xa <-> xb (N, 2) (COLMAP pixels of
    the model's images a, b) under the model's relative pose of a and b; the rays through
    the model's cameras, so their distortion is undone."""
    ca, cb = rec.cameras[a.camera_id], rec.cameras[b.camera_id]
    Ta, Tb = a.cam_from_world().matrix(), b.cam_from_world().matrix()
    E = essential_matrix(Ta[:, :3], Ta[:, 3], Tb[:, :3], Tb[:, 3])
    d = sampson_distance(E, np.asarray(ca.cam_from_img(xa)), np.asarray(cb.cam_from_img(xb)))
    return float(np.median(d)) * 0.5 * (ca.mean_focal_length() + cb.mean_focal_length())


def drop_pairs(db: Path, pairs: list[tuple[int, int]]) -> None:
    """Delete the matches and verified geometry of these image pairs from the database."""
    import pycolmap

    database = pycolmap.Database.open(str(db))
    try:
        for i, j in pairs:
            database.delete_inlier_matches(i, j)
            database.delete_matches(i, j)
    finally:
        database.close()


def sides_of_views(views: list[View], xyz: np.ndarray, look: LookAlikeOptions = LookAlikeOptions(),
                   opts: SideOptions = SideOptions()) -> tuple[dict[str, int], list[PairCheck]]:
    """Each view's side (choose_sides) and the pair comparisons it rests on; views and
    xyz as look_alike.views_of_reconstruction gives them."""
    pairs = side_pairs(views, xyz, look, opts)
    return choose_sides([v.name for v in views], pairs, opts.same_side_below), pairs
