"""SfM at scale (issue 17): photo size, seeds, and growth with the number of views.

    .venv/bin/python benchmarks/sfm_scale.py size   [--sizes 1024,1600,2400,3200]
    .venv/bin/python benchmarks/sfm_scale.py seeds  [--seeds 0-9]
    .venv/bin/python benchmarks/sfm_scale.py growth [--views 50,100,200,400] [--paths random,arc]

size: ../shared/data/herzjesu_p8_full (8 photos, 3072x2048, true cameras) through sfm with
features extracted at each `sfm.max_image_size`, without intrinsics and with the true K:
wall seconds, peak resident memory and the median rotation error after a Sim3 alignment.
seeds: the sample capture (`ibr sample --seed S`, 32 views, 480x360) for each seed.
growth: synthetic captures of N views (`ibr sample --views N --novel 0 --size 640x480
--path P`), ordered (the arc) and unordered (random viewpoints), through sfm with the
default matcher and each mapper: registered share, median rotation error, seconds per photo.
Each row is one fresh workdir (in a temporary folder, or kept under --keep DIR, where a
growth capture already there, P_N/, is used as it is instead of generated again); results
are appended to benchmarks/results/sfm_scale.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IBR = [sys.executable, "-m", "pipeline.cli"]
SHARED = ROOT.parent / "shared" / "data"
OUT = ROOT / "benchmarks" / "results" / "sfm_scale.json"


def run_measured(args: list[str]) -> tuple[float, float]:
    """Run a command; (wall seconds, its own peak resident memory in MB, from wait4)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise subprocess.CalledProcessError(status, args)
    return time.perf_counter() - t0, usage.ru_maxrss / 1024


def run_sfm(photos: Path, workdir: Path, *sets: str) -> dict:
    """`ibr run --until sfm` in its own process: seconds, peak resident memory, and from the
    stage's report the matcher, the final adjustment's principal-point decision and linear
    solver, and how long each of the stage's tasks and the final adjustment's steps took."""
    wall, rss = run_measured([*IBR, "run", str(photos), "--workdir", str(workdir), "--until", "sfm", *sum((["--set", s] for s in sets), [])])
    doc = json.loads((workdir / "out" / "run.json").read_text())
    sfm_seconds = next(s["seconds"] for s in doc["stages"] if s["stage"] == "sfm")
    entry = next(p for p in (workdir / "cache" / "sfm").iterdir() if not p.name.startswith("."))
    report = json.loads((entry / "report.json").read_text())
    tasks = json.loads((entry / "artifact.json").read_text()).get("tasks", [])
    adjustment = report.get("final_adjustment", {})
    return {"wall_s": round(wall, 1), "sfm_s": round(sfm_seconds, 1), "peak_rss_mb": round(rss), "matcher": report["matcher"],
            "principal_point": adjustment.get("principal_point"), "principal_point_sigma": adjustment.get("principal_point_sigma"),
            "tasks_s": {t["task"]: t["seconds"] for t in tasks}, "final_adjustment_s": adjustment.get("seconds"),
            "observed_track_length": adjustment.get("observed_track_length"), "linear_solver": adjustment.get("linear_solver")}


def pose_errors(workdir: Path, gt: Path) -> dict:
    out = subprocess.run([*IBR, "eval-poses", str(workdir), str(gt), "--json"], check=True, cwd=ROOT, capture_output=True, text=True)
    d = json.loads(out.stdout)
    return {k: d[k] for k in ("registered", "total", "median_rotation_deg", "max_rotation_deg", "median_relative_rotation_deg", "median_center_error_rel")}


def true_k(gt: Path) -> str:
    d = json.loads(gt.read_text())
    K = next(iter(d.values()))["K"]
    return f"{K[0][0]},{K[1][1]},{K[0][2]},{K[1][2]}"


def size(args, tmp: Path) -> list[dict]:
    photos = SHARED / "herzjesu_p8_full"
    gt = photos / "ground_truth_cameras.json"
    rows = []
    for n in args.sizes:
        for label, sets in (("no K", ()), ("true K", (f'sfm.intrinsics="{true_k(gt)}"', "sfm.camera_model=PINHOLE"))):
            wd = tmp / f"hj_{n}_{label.replace(' ', '')}"
            row = {"bench": "size", "capture": "herzjesu_p8_full", "max_image_size": n, "intrinsics": label,
                   **run_sfm(photos, wd, f"sfm.max_image_size={n}", *sets), **pose_errors(wd, gt)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    return rows


def seeds(args, tmp: Path) -> list[dict]:
    rows = []
    for seed in args.seeds:
        cap = tmp / f"sample_{seed}"
        subprocess.run([*IBR, "sample", str(cap), "--seed", str(seed), "--novel", "0"], check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        wd = tmp / f"w_{seed}"
        row = {"bench": "seeds", "seed": seed, **run_sfm(cap, wd), **pose_errors(wd, cap / "ground_truth_cameras.json")}
        print(json.dumps(row), flush=True)
        rows.append(row)
    return rows


def growth(args, tmp: Path) -> list[dict]:
    rows = []
    for path in args.paths:
        for n in args.views:
            cap = tmp / f"{path}_{n}"
            t0 = time.perf_counter()
            if not (cap / "ground_truth_cameras.json").exists():
                subprocess.run([*IBR, "sample", str(cap), "--views", str(n), "--novel", "0", "--size", "640x480", "--path", path],
                               check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
            gen_s = time.perf_counter() - t0
            for mapper in args.mappers:
                wd = tmp / f"w_{path}_{n}_{mapper}"
                r = run_sfm(cap, wd, f"sfm.mapper={mapper}")
                row = {"bench": "growth", "path": path, "views": n, "mapper": mapper, "generate_s": round(gen_s, 1), **r,
                       **pose_errors(wd, cap / "ground_truth_cameras.json")}
                row["s_per_photo"] = round(r["sfm_s"] / n, 2)
                print(json.dumps(row), flush=True)
                rows.append(row)
    return rows


def _ints(text: str) -> list[int]:
    if "-" in text and "," not in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(v) for v in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="bench", required=True)
    s = sub.add_parser("size")
    s.add_argument("--sizes", type=_ints, default=[1024, 1600, 2400, 3200])
    s = sub.add_parser("seeds")
    s.add_argument("--seeds", type=_ints, default=list(range(10)))
    s = sub.add_parser("growth")
    s.add_argument("--views", type=_ints, default=[50, 100, 200, 400])
    s.add_argument("--paths", default="random,arc", type=lambda t: t.split(","))
    s.add_argument("--mappers", default="incremental,global", type=lambda t: t.split(","))
    ap.add_argument("--keep", type=Path, default=None, help="keep the captures and workdirs in this folder")
    args = ap.parse_args()
    bench = {"size": size, "seeds": seeds, "growth": growth}[args.bench]
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
        rows = bench(args, args.keep.resolve())
    else:
        with tempfile.TemporaryDirectory(prefix="ibr-sfm-scale-") as tmp:
            rows = bench(args, Path(tmp))
    doc = json.loads(OUT.read_text()) if OUT.is_file() else {"rows": []}
    stamp = time.strftime("%Y-%m-%d %H:%M")
    doc["rows"] += [{**r, "when": stamp, "command": " ".join(["benchmarks/sfm_scale.py", *sys.argv[1:]])} for r in rows]
    OUT.write_text(json.dumps(doc, indent=1))


if __name__ == "__main__":
    main()
