"""Mesh accuracy against the sample capture's true geometry (Chamfer distance).

    .venv/bin/python benchmarks/mesh_accuracy.py SAMPLE_DIR WORKDIR

The fused mesh (WORKDIR's last mesh stage) is moved into the true frame by the Sim3 of
the camera centres (as `ibr eval-poses`). Both surfaces are sampled uniformly (200k
points); the true samples are restricted to those a training camera sees (ray cast, in
its frame), since no method can reconstruct what no photo shows. Reported: accuracy
(mean/median distance from the mesh to the truth), completeness (truth to the mesh), the
Chamfer distance (their mean), each as a fraction of the extent of the seen true surface
(its bounding-box diagonal), and the share of true samples within 1 % of it.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main():
    from pipeline.core.cache import Cache
    from pipeline.io.colmap import model_cameras
    from pipeline.eval.poses import load_gt_cameras, pose_errors
    from pipeline.geometry.transforms import Sim3
    from pipeline.io.o3d import import_open3d
    from pipeline.stages.split import read_split

    o3d = import_open3d()
    sample, wd = Path(sys.argv[1]), Path(sys.argv[2])
    doc = json.loads((wd / "out" / "run.json").read_text())
    keys = {s["stage"]: s["key"] for s in doc["stages"]}
    cache = Cache(wd)
    est_cams = model_cameras(cache.path("sfm", keys["sfm"]) / "sparse" / "0")
    gt_cams = load_gt_cameras(sample / "ground_truth_cameras.json")
    e = pose_errors(est_cams, gt_cams)
    sim = Sim3(e["sim3"]["scale"], np.asarray(e["sim3"]["R"]), np.asarray(e["sim3"]["t"]))
    est = o3d.io.read_triangle_mesh(str(cache.path("mesh", keys["mesh"]) / "mesh.ply"))
    est.vertices = o3d.utility.Vector3dVector(sim.apply(np.asarray(est.vertices)))
    gt = o3d.io.read_triangle_mesh(str(sample / "scene_mesh.ply"))
    p_est = np.asarray(est.sample_points_uniformly(200_000).points)
    p_gt = np.asarray(gt.sample_points_uniformly(400_000).points)
    # keep the true samples some training camera sees
    split = read_split(cache.load("split", keys["split"]))
    train = [gt_cams[n] for n in gt_cams if n in set(split.train)]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(gt))
    seen = np.zeros(len(p_gt), bool)
    for c in train:
        uv, z = c.project(p_gt)
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
        d = p_gt[inside] - c.center
        dist = np.linalg.norm(d, axis=1)
        rays = np.concatenate([np.broadcast_to(c.center, d.shape), d / dist[:, None]], 1).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        idx = np.flatnonzero(inside)
        seen[idx[np.abs(t - dist) < 1e-3 * dist + 1e-4]] = True
    p_gt = p_gt[seen]
    extent = float(np.linalg.norm(p_gt.max(0) - p_gt.min(0)))
    acc = cKDTree(p_gt).query(p_est)[0]
    comp = cKDTree(p_est).query(p_gt)[0]
    res = {
        "extent": extent,
        "accuracy_mean_rel": float(acc.mean() / extent),
        "accuracy_median_rel": float(np.median(acc) / extent),
        "completeness_mean_rel": float(comp.mean() / extent),
        "completeness_median_rel": float(np.median(comp) / extent),
        "chamfer_rel": float((acc.mean() + comp.mean()) / 2 / extent),
        "true_within_1pct": float(np.mean(comp < 0.01 * extent)),
        "seen_true_samples": int(len(p_gt)),
    }
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
