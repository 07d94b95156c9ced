"""Where incremental mapping's time goes (issue 17): its adjustments, from COLMAP's own log.

    .venv/bin/python benchmarks/sfm_mapping_profile.py WORKDIR [--db DB] [--log LOG]

Maps WORKDIR's matched database (built as benchmarks/sfm_mapping.py builds it, and shared
with it) with the sfm stage's incremental options and COLMAP's log on, written to LOG
(default: a temporary file); then sums the seconds its bundle-adjustment reports give, by
kind: global (every registered photo; "Retriangulation and Global bundle adjustment" and the
initial pair's), local (the photos around each new one) and pose (each new photo's pose
alone), and for each global refinement the photos registered, its adjustments and their
seconds. What no report covers (registration, triangulation, track merging, the solver's
set-up outside its timer) is the mapping's wall time less their sum. Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def adjustment_seconds(log: str) -> dict:
    """{"global"|"local"|"pose": [seconds, count]} and the global refinements
    [[photos registered, adjustments, seconds]] from a COLMAP mapping log."""
    kinds = {"global": [0.0, 0], "local": [0.0, 0], "pose": [0.0, 0]}
    refinements = []
    phase, report, frames = "local", None, 0
    for line in log.splitlines():
        if m := re.search(r"num_reg_frames=(\d+)", line):
            frames = int(m.group(1))
        if "Registering image #" in line or "Registering initial" in line:
            phase = "local"
        elif "Global bundle adjustment" in line:
            phase = "global"
            refinements.append([frames, 0, 0.0])
        if "Bundle adjustment report" in line:
            report = phase
        elif "Pose refinement report" in line:
            report = "pose"
        elif report and (m := re.search(r"Time : ([\d.]+) \[s\]", line)):
            kinds[report][0] += float(m.group(1))
            kinds[report][1] += 1
            if report == "global":
                refinements[-1][1] += 1
                refinements[-1][2] += float(m.group(1))
            report = None
    return {"adjustments": {k: [round(s, 1), n] for k, (s, n) in kinds.items()},
            "global_refinements": [[f, n, round(s, 1)] for f, n, s in refinements]}


def main() -> None:
    import pycolmap

    from benchmarks._sfm_database import matched_capture
    from pipeline.io import glog
    from pipeline.stages.sfm.mapping import incremental_options, map_database

    ap = argparse.ArgumentParser()
    ap.add_argument("workdir", type=Path)
    ap.add_argument("--db", type=Path)
    ap.add_argument("--log", type=Path)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        c = matched_capture(a.workdir, a.db, Path(tmp))
        run = Path(tmp) / "run"
        run.mkdir()
        shutil.copy(c.db, run / "database.db")
        log = a.log or Path(tmp) / "mapping.log"
        with open(log, "wb") as f, glog.stderr_to(f):
            pycolmap.logging.minloglevel = 0
            pycolmap.logging.verbose_level = 1  # the adjustments' reports
            t0 = time.perf_counter()
            try:
                rec = map_database(c.ctx, run / "database.db", c.manifest.images_dir, run / "mapping", c.fixed_camera,
                                       len(c.manifest.photos), options=incremental_options(c.params, c.fixed_camera))
            finally:
                wall = time.perf_counter() - t0
        result = {"capture": str(a.workdir), "photos": len(c.manifest.photos), "registered": rec.num_reg_images(),
                  "mapping_s": round(wall, 1), **adjustment_seconds(log.read_text(errors="replace"))}
        result["outside_adjustments_s"] = round(wall - sum(s for s, _ in result["adjustments"].values()), 1)
        print(json.dumps(result))


if __name__ == "__main__":
    main()
