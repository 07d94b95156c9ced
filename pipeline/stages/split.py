"""split: which registered views build the proxy and which are held out for scoring.

The 3DGS / Mip-NeRF 360 protocol: sort the registered image names; every
`holdout_every`-th (index % holdout_every == 0) is held out. `holdout_every = 0` holds
out nothing (a video from every photo; evaluation then scores only novel views).
Output: `split.json` {"train": [names], "test": [names]}.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from ..core.cache import Artifact
from ..core.params import ParamError, Params, param
from ..core.stage import Stage, StageContext
from .sfm import read_sfm


@dataclass(frozen=True)
class SplitParams(Params):
    holdout_every: int = param(8, "every n-th registered view (sorted names) is held out for scoring; 0 = none", ge=0)

    def check(self) -> None:
        if self.holdout_every == 1:
            raise ParamError("holdout_every", 1, "expected 0 (none) or >= 2")


def split_names(names: list[str], every: int) -> tuple[list[str], list[str]]:
    names = sorted(names)
    if every <= 0:
        return names, []
    test = [n for i, n in enumerate(names) if i % every == 0]
    train = [n for i, n in enumerate(names) if i % every != 0]
    return train, test


def run(ctx: StageContext) -> dict:
    train, test = split_names(read_sfm(ctx.inputs["sfm"]).registered, ctx.params.holdout_every)
    (ctx.out / "split.json").write_text(json.dumps({"train": train, "test": test}, indent=1))
    return {"train": len(train), "test": len(test)}


@dataclass(frozen=True)
class Split:
    """Registered image names that build the proxy (train) and that are held out (test)."""

    train: list[str]
    test: list[str]


def read_split(artifact: Artifact) -> Split:
    doc = json.loads(artifact.file("split.json").read_text())
    return Split(list(doc["train"]), list(doc["test"]))


STAGE = Stage(
    name="split",
    version="1",
    params=SplitParams,
    needs=("sfm",),
    run=run,
    summary="hold out every 8th registered view (sorted names) for evaluation",
)
