"""What benchmarks/sfm_mapping.py and sfm_refine.py share: a capture's matched database
built once with the sfm stage's own extraction and matching, and the stage's final-adjustment options."""

from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass
class MatchedCapture:
    """A workdir's capture with its database matched as the sfm stage matches it."""

    ctx: object  # StageContext of an sfm stage writing into a temporary folder
    manifest: object  # the ingest stage's Manifest
    params: object  # SfmParams (the defaults)
    fixed_camera: bool  # the intrinsics were given
    db: Path  # the matched database (copy it before mapping: mapping writes to it)
    focal_priors: dict  # {camera_id: EXIF focal length in px}
    matcher: str


def matched_capture(workdir: Path, db: Path | None, tmp: Path) -> MatchedCapture:
    """Extraction and matching of WORKDIR's ingested photos into `db` (default
    WORKDIR/mapping_bench.db, kept, with the focal priors beside it as DB.json), or the
    database already there."""
    import pycolmap

    from pipeline.core.cache import Cache
    from pipeline.core.progress import StageProgress
    from pipeline.core.stage import StageContext
    from pipeline.io import glog
    from pipeline.stages.ingest import read_manifest
    from pipeline.stages.sfm.matching import match_into_database, reader_options
    from pipeline.stages.sfm.params import SfmParams

    glog.quiet()
    doc = json.loads((workdir / "out" / "run.json").read_text())
    cache = Cache(workdir)
    ingest = next(cache.load(s["stage"], s["key"]) for s in doc["stages"] if s["stage"] == "ingest")
    manifest = read_manifest(ingest)
    params = SfmParams()
    db = db or workdir / "mapping_bench.db"
    ctx = StageContext(stage="sfm", params=params, inputs={"ingest": ingest}, out=tmp, progress=StageProgress("sfm", enabled=False))
    reader, fixed = reader_options(params, manifest)
    if not db.exists():
        t0 = time.perf_counter()
        pycolmap.set_random_seed(params.seed)
        work = tmp / "match"
        work.mkdir()
        priors, matcher = match_into_database(ctx, work / "database.db", manifest, work, reader, fixed)
        shutil.copy(work / "database.db", db)
        Path(f"{db}.json").write_text(json.dumps({"focal_priors": priors, "matcher": matcher, "seconds": time.perf_counter() - t0}))
        print(f"extraction and matching ({matcher}): {time.perf_counter() - t0:.0f} s", flush=True)
    meta = json.loads(Path(f"{db}.json").read_text())
    priors = {int(k): v for k, v in meta["focal_priors"].items()}
    return MatchedCapture(ctx, manifest, params, fixed, db, priors, meta["matcher"])


def parse_arguments(variants: dict) -> argparse.Namespace:
    """WORKDIR TRUTH.json [--db DB] [--variants a,b]: the command line of both benchmarks."""
    ap = argparse.ArgumentParser()
    ap.add_argument("workdir", type=Path)
    ap.add_argument("truth", type=Path)
    ap.add_argument("--db", type=Path, help="[default: WORKDIR/mapping_bench.db]")
    ap.add_argument("--variants", default=",".join(variants))
    return ap.parse_args()


def stage_refine_options(c: MatchedCapture, solver_settings: dict | None = None):
    """The RefineOptions the sfm stage's final adjustment runs under for this capture, with
    `solver_settings` {option path: value} on its bundle adjustments where given."""
    from pipeline.stages.sfm.refine import RefineOptions

    p = c.params
    return RefineOptions(loss=p.refine_loss, loss_scale=p.refine_loss_scale, refine_intrinsics=not c.fixed_camera,
                         principal_point=p.refine_principal_point, focal_priors=c.focal_priors,
                         solver_settings=tuple((solver_settings or {}).items()))
