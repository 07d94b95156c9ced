"""The stage registry and the methods (proxy families) built on it."""

from __future__ import annotations

from ..dag import Stage
from . import depth, evaluate, gaussians, ingest, ldi, mesh, path, planar, sfm, split, video

STAGES: dict[str, Stage] = {
    s.name: s for s in (ingest.STAGE, sfm.STAGE, split.STAGE, depth.STAGE, planar.STAGE, mesh.STAGE, ldi.STAGE, gaussians.STAGE, path.STAGE, video.STAGE, evaluate.STAGE)
}

# Each method's proxy stage. A method whose stage is missing from STAGES is not built yet.
METHODS: dict[str, str] = {"planar": "planar", "mesh": "mesh", "ldi": "ldi", "gs": "gaussians"}

# The stage a plain `ibr run` ends with, and the one `--eval` adds.
FINAL_STAGE = "video"
EVAL_STAGE = "evaluate"


def available_methods() -> list[str]:
    return [m for m, stage in METHODS.items() if stage in STAGES]
