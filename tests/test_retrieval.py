"""Image retrieval for captures too large to match every pair (issue 17)."""

import json

import numpy as np
import pytest

from pipeline.stages.sfm import retrieval


def _path_similarity(n: int, ordered: bool, seed: int = 0) -> np.ndarray:
    """Photos along a path: similarity falls with the distance along it; names in path
    order, or shuffled."""
    pos = np.arange(n, dtype=float)
    if not ordered:
        pos = np.random.default_rng(seed).permutation(pos)
    return np.exp(-np.abs(pos[:, None] - pos[None]) / 3.0)


def test_photos_in_path_order_are_told_from_shuffled_ones():
    assert retrieval.is_ordered(_path_similarity(60, ordered=True))
    assert not retrieval.is_ordered(_path_similarity(60, ordered=False))
    assert not retrieval.is_ordered(_path_similarity(8, ordered=True)), "too few photos to tell"


def test_retrieval_and_loop_closure_pairs():
    sim = _path_similarity(30, ordered=True)
    pairs = retrieval.retrieval_pairs(sim, 4)
    assert all(i < j for i, j in pairs) and all(abs(i - j) <= 4 for i, j in pairs)
    assert len(pairs) == len({p for p in pairs})
    # a path that comes back: photo 29 looks like photo 0
    sim[0, 29] = sim[29, 0] = 0.99
    loops = retrieval.loop_pairs(sim, min_gap=10)
    assert (0, 29) in loops and all(j - i >= 10 for i, j in loops)


def test_the_vocabulary_ranks_photos_that_share_features_first():
    rng = np.random.default_rng(0)
    scene = [rng.integers(0, 255, (400, 128)).astype(np.uint8) for _ in range(4)]  # four places
    photos = [np.concatenate([scene[k // 3][rng.choice(400, 250, replace=False)], rng.integers(0, 255, (50, 128)).astype(np.uint8)])
              for k in range(12)]  # three photos of each place
    sim = retrieval.similarities(photos)
    for i, row in enumerate(retrieval.nearest(sim, 2)):
        assert {j // 3 for j in row} == {i // 3}, (i, row)


@pytest.mark.slow
def test_unordered_photos_beyond_the_exhaustive_limit_are_matched_by_retrieval(tmp_path):
    from pipeline.core.config import build_config
    from pipeline.core.run import run_pipeline
    from pipeline.eval.poses import load_gt_cameras, pose_errors
    from pipeline.io.colmap import model_cameras
    from sample_data_gen import generate

    photos = generate(tmp_path / "random", views=16, novel=0, width=320, height=240, path="random")
    cfg = build_config(None, ("sfm.exhaustive_max_images=8", "sfm.retrieval_neighbors=10"), {})
    _, arts = run_pipeline(photos, tmp_path / "w", cfg, until="sfm", show_progress=False)
    report = json.loads(arts["sfm"].file("report.json").read_text())
    assert report["matcher"] == "retrieval" and len(report["registered"]) == 16
    err = pose_errors(model_cameras(arts["sfm"].file("sparse/0")), load_gt_cameras(photos / "ground_truth_cameras.json"))
    assert err["median_rotation_deg"] < 0.2
