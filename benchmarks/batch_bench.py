"""Wall time of a 4-capture batch with 1 and with 2 local workers.

    .venv/bin/python benchmarks/batch_bench.py [--out benchmarks/results/batch.json]

Four synthetic captures (12 views, 320x240, seeds 0-3), method planar, 2 s videos, no
evaluation; each run starts from empty workdirs.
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main():
    from sample_data_gen import generate

    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "batch.json"))
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="ibr-batch-"))
    caps = [generate(tmp / f"cap{i}", views=12, novel=0, width=320, height=240, seed=i) for i in range(4)]
    res = {}
    for workers in (1, 2):
        root = tmp / f"w{workers}"
        f = tmp / f"batch{workers}.toml"
        jobs = "".join(f'\n[[jobs]]\nname = "cap{i}"\nphotos = "{c}"\n' for i, c in enumerate(caps))
        f.write_text(f'[defaults]\nmethods = ["planar"]\neval = false\nworkdir_root = "{root}"\nset = {{ "path.duration" = 2.0 }}\n{jobs}')
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pipeline.cli", "batch", str(f), "--workers", str(workers)], check=True, cwd=ROOT,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        res[f"workers_{workers}_s"] = round(time.perf_counter() - t0, 1)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res, indent=1))
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
