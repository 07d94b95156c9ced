"""A large capture end to end (issue 17): wall time, peak memory and held-out quality.

    .venv/bin/python benchmarks/e2e_scale.py CAPTURE [--config fast] [--method M] [--max-size 0,1600] [--work DIR]

CAPTURE is a capture with novel views, e.g. `ibr sample BIG --views 100 --size 4000x3000`.
For each --max-size (0: the photos as they are; else `ibr run --max-size M`, the same
capture given at that size), a fresh workdir runs `ibr run CAPTURE --config C --eval` in
its own process: wall seconds, peak resident memory (wait4: the largest of the process
and the stage processes it waited for), each stage's seconds from out/run.json, and the
held-out and novel PSNR from out/metrics.json. Appends to benchmarks/results/e2e_scale.json
after each run.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
IBR = [sys.executable, "-m", "pipeline.cli"]
OUT = ROOT / "benchmarks" / "results" / "e2e_scale.json"


def run_measured(args: list[str], log: Path) -> tuple[float, float]:
    """Run a command, its output to `log`; (wall seconds, peak resident memory in MB)."""
    t0 = time.perf_counter()
    with log.open("w") as f:
        proc = subprocess.Popen(args, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(proc.pid, 0)
    if status != 0:
        raise subprocess.CalledProcessError(status, args)
    return time.perf_counter() - t0, usage.ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("capture", type=Path)
    ap.add_argument("--config", default="fast")
    ap.add_argument("--method", default=None, help="the method (default: the config's)")
    ap.add_argument("--max-size", default="0", help="comma-separated; 0 = the photos as they are")
    ap.add_argument("--work", type=Path, default=None, help="keep the workdirs here (default: a temporary folder)")
    args = ap.parse_args()
    base = args.work or Path(tempfile.mkdtemp(prefix="ibr_e2e_"))
    base.mkdir(parents=True, exist_ok=True)
    history = json.loads(OUT.read_text()) if OUT.is_file() else []
    entry = {"date": time.strftime("%Y-%m-%d"), "cpus": os.cpu_count(), "runs": []}
    history.append(entry)
    for size in (int(s) for s in args.max_size.split(",")):
        name = f"{args.config}_{args.method}_{size}" if args.method else f"{args.config}_{size}"
        wd = base / name
        shutil.rmtree(wd, ignore_errors=True)
        cmd = [*IBR, "run", str(args.capture.resolve()), "--workdir", str(wd), "--config", args.config, "--eval"]
        if args.method:
            cmd += ["--method", args.method]
        if size:
            cmd += ["--max-size", str(size)]
        wall, rss = run_measured(cmd, base / f"{name}.log")
        doc = json.loads((wd / "out" / "run.json").read_text())
        metrics = json.loads((wd / "out" / "metrics.json").read_text())
        row = {
            "capture": str(args.capture), "config": args.config, "method": doc["config"]["method"], "max_size": size, "wall_s": round(wall, 1), "peak_rss_mb": round(rss),
            "stages_s": {s["stage"]: round(s["seconds"], 1) for s in doc["stages"]},
            "heldout_psnr": round(metrics["heldout"]["psnr"], 2), "novel_psnr": round(metrics["novel"]["psnr"], 2) if metrics.get("novel") else None,
        }
        entry["runs"].append(row)
        OUT.write_text(json.dumps(history, indent=1))  # after each run: an interrupted later run loses none
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
