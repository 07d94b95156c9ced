"""Fault soak (issue 19): many kill -9 inside the stages of a full run, then one run to the
end, compared with an uninterrupted run of the same capture.

    .venv/bin/python benchmarks/faults.py [--kills 50] [--method mesh] [--seed 0]

A small synthetic capture (16 views, 320x240) goes through `ibr run --method M --eval`
once uninterrupted (the reference, with each stage's time). Then, in a fresh workdir
completed once, each of --kills rounds removes the artifact of a stage drawn at random
(weighted by its time, so the long stages get most kills), starts the run again and kills
it after a random share of that stage's reference time plus the start-up (the stage
running at the kill is read off the cache's temporary folders). After every kill no
published artifact may fail a full re-hash. A final run completes it. Recorded in
benchmarks/results/faults.json: the stages each kill landed in, artifacts failing a re-hash
(must be none), temporaries left behind (none), whether every stage key equals the
reference's, and the held-out PSNR of both (sfm and what follows may differ slightly:
COLMAP's threaded matching is not bit-deterministic).
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
IBR = [sys.executable, "-m", "pipeline.cli"]


def running_stage(workdir: Path) -> str | None:
    tmps = sorted((workdir / "cache").glob("*/.tmp-*"), key=lambda p: p.stat().st_mtime) if (workdir / "cache").is_dir() else []
    return tmps[-1].parent.name if tmps else None


def main() -> None:
    from pipeline.core.cache import Cache

    ap = argparse.ArgumentParser()
    ap.add_argument("--kills", type=int, default=50)
    ap.add_argument("--method", default="mesh")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    rng = random.Random(a.seed)
    tmp = Path(tempfile.mkdtemp(prefix="ibr-faults-"))
    cap = tmp / "capture"
    subprocess.run([*IBR, "sample", str(cap), "--views", "16", "--novel", "0", "--size", "320x240"], check=True, stdout=subprocess.DEVNULL)
    sets = ["--set", "path.duration=2", "--set", "path.fps=10", "--set", "depth.scale=0.5", "--set", "depth.num_depths=64"]
    run = lambda wd: [*IBR, "run", str(cap), "--workdir", str(wd), "--method", a.method, "--eval", *sets]  # noqa: E731
    t0 = time.perf_counter()
    subprocess.run(run(tmp / "reference"), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t_ref = time.perf_counter() - t0
    ref_doc = json.loads((tmp / "reference" / "out" / "run.json").read_text())
    seconds = {s["stage"]: float(s.get("seconds") or 0.0) for s in ref_doc["stages"]}
    startup = 3.0  # the interpreter, imports and planning before the first stage
    wd = tmp / "killed"
    subprocess.run(run(wd), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    names = sorted(seconds)
    hits = collections.Counter()
    for _ in range(a.kills):
        stage = rng.choices(names, weights=[seconds[n] + 0.5 for n in names])[0]
        Cache(wd).remove(stage)
        proc = subprocess.Popen(run(wd), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.0, startup + seconds[stage]))
        landed = running_stage(wd) if proc.poll() is None else "(finished first)"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        hits[landed or "(before or between stages)"] += 1
        bad = [f"{e.stage}/{e.key[:12]}" for e in Cache(wd).entries() if Cache(wd).verify(e.stage, e.key, deep=True)[0] != "ok"]
        if bad:
            raise SystemExit(f"a published artifact fails its re-hash after a kill: {bad}")
    subprocess.run(run(wd), check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    got_doc = json.loads((wd / "out" / "run.json").read_text())
    ref_keys = {s["stage"]: s["key"] for s in ref_doc["stages"]}
    got_keys = {s["stage"]: s["key"] for s in got_doc["stages"]}
    metric = lambda d: json.loads((d / "out" / "metrics.json").read_text())["heldout"]["psnr"]  # noqa: E731
    out = {
        "command": " ".join(["benchmarks/faults.py", *sys.argv[1:]]),
        "method": a.method,
        "kills": a.kills,
        "reference_seconds": round(t_ref, 1),
        "reference_stage_seconds": {k: round(v, 1) for k, v in seconds.items()},
        "kills_by_stage": dict(hits),
        "corrupt_after_final_run": [f"{e.stage}/{e.key[:12]}" for e in Cache(wd).entries() if Cache(wd).verify(e.stage, e.key, deep=True)[0] != "ok"],
        "temporaries_left": [str(p) for p in (wd / "cache").glob("*/.tmp-*")],
        "same_keys_as_reference": [s for s in ref_keys if ref_keys[s] == got_keys.get(s)],
        "other_keys": [s for s in ref_keys if ref_keys[s] != got_keys.get(s)],
        "heldout_psnr_reference": metric(tmp / "reference"),
        "heldout_psnr_after_kills": metric(wd),
    }
    print(json.dumps(out, indent=1))
    (ROOT / "benchmarks" / "results" / "faults.json").write_text(json.dumps(out, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
