"""Closing the loops of a path that was matched again with few neighbours.

Where a sequentially matched path jumps across a symmetry, the sfm stage matches each
photo with only its next few (mapping.mend_path_jumps). That drops the loop closures too:
a video that passes one side of the scene twice is then joined only through the frames in
between, and the two passes drift apart (the same floor reconstructed twice, a few pixels
off). Here the continuous model says where the path comes back: photos far apart in the
capture order whose cameras are close and look the same way. Those pairs are matched, the
verified ones the model does not explain (matched across the symmetry, as the dropped
long-range pairs were) are deleted again, and the database is mapped again.

Conventions: cameras in capture order (sorted names); R, t world-to-camera; distances in
the model's units.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...core.stage import StageContext
from ...geometry.camera import Camera, cameras_from_reconstruction

MAX_ANGLE_DEG = 30.0  # candidates look the same way within this
MAX_DISTANCE = 0.5  # and stand within this share of the photos' median depth of their points
NEIGHBORS = 5  # the nearest candidates per photo, by centre distance
EXPLAINED = 0.0125  # a verified pair's median Sampson distance under the model, as a share of the longest image side, up to which the model explains it


def median_point_depth(rec) -> float:
    """The median over registered images of the median depth of the points each observes."""
    depths = []
    for im in rec.images.values():
        if not im.has_pose:
            continue
        ids = [p.point3D_id for p in im.points2D if p.has_point3D()]
        if ids:
            pose = im.cam_from_world().matrix()
            xyz = np.array([rec.points3D[i].xyz for i in ids])
            depths.append(float(np.median(xyz @ pose[:, :3].T[:, 2] + pose[2, 3])))
    return float(np.median(depths)) if depths else 0.0


def loop_candidates(cams: list[Camera], depth: float, gap: int) -> list[tuple[str, str]]:
    """Pairs of photos more than `gap` apart in capture order (`cams` sorted by name) that
    the model places within MAX_DISTANCE * `depth` of each other, looking the same way
    within MAX_ANGLE_DEG: each photo's NEIGHBORS nearest such, as (earlier, later) names."""
    if len(cams) < 2 or depth <= 0:
        return []
    centres = np.array([c.center for c in cams])
    forward = np.array([c.R[2] for c in cams])
    order = np.arange(len(cams))
    pairs: set[tuple[int, int]] = set()
    for i in range(len(cams)):
        dist = np.linalg.norm(centres - centres[i], axis=1)
        angle = np.degrees(np.arccos(np.clip(forward @ forward[i], -1.0, 1.0)))
        ok = (np.abs(order - i) > gap) & (angle <= MAX_ANGLE_DEG) & (dist <= MAX_DISTANCE * depth)
        nearest = np.flatnonzero(ok)[np.argsort(dist[ok], kind="stable")][:NEIGHBORS]
        pairs.update((min(i, int(j)), max(i, int(j))) for j in nearest)
    return [(cams[i].name, cams[j].name) for i, j in sorted(pairs)]


def close_loops(ctx: StageContext, db: Path, images: Path, work: Path, rec, fixed_camera: bool, num_photos: int, gap: int):
    """Match the loop candidates of the continuous model `rec` into `db` (the database it
    was mapped from, changed in place), delete the verified ones it does not explain, and
    map again. Returns (the new model, the pairs it explained), or (None, 0) where there is
    no candidate or none the model explains."""
    from .mapping import map_database
    from .matching import match_pairs
    from .sides import drop_pairs, median_sampson_px, verified_matches

    cams = sorted(cameras_from_reconstruction(rec), key=lambda c: c.name)
    candidates = loop_candidates(cams, median_point_depth(rec), gap)
    if not candidates:
        return None, 0
    pairs_file = work / "loop_candidates.txt"
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in candidates))
    match_pairs(ctx, db, pairs_file, f"{len(candidates)} pairs where the path comes back")
    images_by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    explained, unexplained = 0, []
    for i, j, a, b, xa, xb in verified_matches(db, images_by_name, set(candidates)):
        cam = rec.cameras[images_by_name[a].camera_id]
        if median_sampson_px(rec, images_by_name[a], images_by_name[b], xa, xb) <= EXPLAINED * max(cam.width, cam.height):
            explained += 1
        else:
            unexplained.append((i, j))
    drop_pairs(db, unexplained)
    ctx.info(
        f"loop closures: {explained} of {len(candidates)} pairs where the path comes back matched as the model places them"
        + (f", {len(unexplained)} that it does not explain left out" if unexplained else "")
    )
    if not explained:
        return None, 0
    return map_database(ctx, db, images, work / "mapping_loops", fixed_camera, num_photos), explained
