"""SfM accuracy, cache behaviour and pipeline overhead.

    .venv/bin/python benchmarks/sfm_bench.py [--out benchmarks/results/sfm.json]

1. Sample capture (32 views, 480x360): pose errors after Sim3 alignment, --repeats
   identical runs in separate workdirs (pycolmap's threaded extraction and matching are
   not bit-deterministic, so the figure moves a little from run to run).
2. ../shared/data/herzjesu_p8 without intrinsics, and with the true K (PINHOLE fixed),
   --repeats runs each.
3. Cache: a no-change re-run (wall seconds, stages computed), an sfm-parameter change.
4. Overhead: the sfm stage vs the same pycolmap calls made directly, side by side.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


IBR = [sys.executable, "-m", "pipeline.cli"]


def ibr(*args) -> float:
    t0 = time.perf_counter()
    subprocess.run([*IBR, *map(str, args)], check=True, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t0


def poses(workdir: Path, gt: Path) -> dict:
    out = subprocess.run([*IBR, "eval-poses", str(workdir), str(gt), "--json"], check=True, cwd=ROOT, capture_output=True, text=True)
    d = json.loads(out.stdout)
    d.pop("sim3")
    return d


def repeat_poses(photos: Path, workdir: Path, gt: Path, *extra) -> dict:
    """A fresh `ibr run --until sfm` in its own workdir, scored against `gt`."""
    ibr("run", photos, "--workdir", workdir, "--until", "sfm", *extra)
    return poses(workdir, gt)


def stage_seconds(workdir: Path, stage: str) -> float:
    doc = json.loads((workdir / "out" / "run.json").read_text())
    return next(s["seconds"] for s in doc["stages"] if s["stage"] == stage)


def direct_pycolmap(images: Path, work: Path) -> float:
    """The sfm stage's pycolmap calls, made directly with the same options."""
    import pycolmap

    pycolmap.logging.minloglevel = 2
    work.mkdir(parents=True)
    t0 = time.perf_counter()
    pycolmap.set_random_seed(0)
    db = work / "db.db"
    ex = pycolmap.FeatureExtractionOptions()
    ex.sift.estimate_affine_shape = True
    ex.sift.domain_size_pooling = True
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "SIMPLE_RADIAL"
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader, extraction_options=ex)
    pycolmap.match_exhaustive(db)
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = 0
    (work / "sparse").mkdir()
    recs = pycolmap.incremental_mapping(db, images, work / "sparse", options=opts)
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    # the stage's final bundle adjustments (Cauchy loss, principal-point test): the same
    # pycolmap calls, through the same thin function
    from pipeline.stages.sfm.refine import RefineOptions, refine

    rec = refine(rec, RefineOptions())
    (work / "raw").mkdir()
    rec.write_binary(str(work / "raw"))
    pycolmap.undistort_images(str(work / "und"), str(work / "raw"), str(images))
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "sfm.json"))
    ap.add_argument("--repeats", type=int, default=3, help="identical runs per capture for the pose figures")
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="ibr-bench-"))
    res = {}
    sample = tmp / "sample"
    t0 = time.perf_counter()
    ibr("sample", sample)
    res["sample_generation_s"] = time.perf_counter() - t0
    wd = tmp / "w_sample"
    res["sample_first_run_s"] = ibr("run", sample, "--workdir", wd, "--until", "sfm")
    res["sample_poses"] = poses(wd, sample / "ground_truth_cameras.json")
    res["sample_sfm_stage_s"] = stage_seconds(wd, "sfm")
    res["sample_poses_repeats"] = [res["sample_poses"]] + [
        repeat_poses(sample, tmp / f"w_sample_{i}", sample / "ground_truth_cameras.json") for i in range(1, a.repeats)
    ]
    res["sample_rerun_s"] = ibr("run", sample, "--workdir", wd, "--until", "sfm")
    doc = json.loads((wd / "out" / "run.json").read_text())
    res["sample_rerun_computed"] = [s["stage"] for s in doc["stages"] if s["computed"]]
    ibr("run", sample, "--workdir", wd, "--until", "sfm", "--set", "sfm.max_features=6000")
    doc = json.loads((wd / "out" / "run.json").read_text())
    res["sfm_param_change_computed"] = [s["stage"] for s in doc["stages"] if s["computed"]]
    renamed = tmp / "renamed sample"
    shutil.copytree(sample, renamed)
    ibr("run", renamed, "--workdir", wd, "--until", "sfm")
    doc = json.loads((wd / "out" / "run.json").read_text())
    res["renamed_folder_computed"] = [s["stage"] for s in doc["stages"] if s["computed"]]
    # ingested images are what sfm sees: use them for the direct calls
    ingest_key = next(s["key"] for s in doc["stages"] if s["stage"] == "ingest")
    res["direct_pycolmap_s"] = direct_pycolmap(wd / "cache" / "ingest" / ingest_key / "images", tmp / "direct")

    hj = ROOT.parent / "shared" / "data" / "herzjesu_p8"
    if hj.is_dir():
        gt_json = hj / "ground_truth_cameras.json"
        runs = [repeat_poses(hj, tmp / f"w_hj_{i}", gt_json) for i in range(a.repeats)]
        res["herzjesu_poses"], res["herzjesu_poses_repeats"] = runs[0], runs
        K = np.array(next(iter(json.loads(gt_json.read_text()).values()))["K"])
        intr = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
        runs = [
            repeat_poses(hj, tmp / f"w_hj_k_{i}", gt_json, "--intrinsics", intr, "--camera-model", "PINHOLE") for i in range(a.repeats)
        ]
        res["herzjesu_known_K_poses"], res["herzjesu_known_K_poses_repeats"] = runs[0], runs
    for key in [k for k in res if k.endswith("_repeats")]:
        med = [r["median_rotation_deg"] for r in res[key]]
        res[key.replace("_repeats", "_median_rotation_range_deg")] = [min(med), max(med)]
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
