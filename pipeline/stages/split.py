"""split: which registered views build the proxy and which are held out for scoring.

The 3DGS / Mip-NeRF 360 protocol: sort the registered image names; every
`holdout_every`-th (index % holdout_every == 0) is held out. `holdout_every = 0` holds
out nothing (a video from every photo; evaluation then scores only novel views).
Output: `split.json` {"train": [names], "test": [names]}.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from ..dag import Stage, StageContext


@dataclass(frozen=True)
class SplitParams:
    holdout_every: int = 8

    def __post_init__(self):
        if self.holdout_every < 0 or self.holdout_every == 1:
            raise ValueError("split.holdout_every must be 0 (none) or >= 2")


def split_names(names: list[str], every: int) -> tuple[list[str], list[str]]:
    names = sorted(names)
    if every <= 0:
        return names, []
    test = [n for i, n in enumerate(names) if i % every == 0]
    train = [n for i, n in enumerate(names) if i % every != 0]
    return train, test


def run(ctx: StageContext) -> dict:
    report = json.loads(ctx.inputs["sfm"].file("report.json").read_text())
    train, test = split_names(report["registered"], ctx.params.holdout_every)
    (ctx.out / "split.json").write_text(json.dumps({"train": train, "test": test}, indent=1))
    return {"train": len(train), "test": len(test)}


def read_split(artifact) -> dict:
    return json.loads(artifact.file("split.json").read_text())


def training_views(sfm_artifact, split_artifact) -> list:
    """[(Camera, (H, W, 3) float32 RGB in [0, 1])] of the training views: the undistorted
    model's cameras and photos, sorted by name."""
    from ..camera import cameras_from_reconstruction
    from ..colmap_io import read_model
    from ..imaging import read_rgb_float

    train = set(read_split(split_artifact)["train"])
    cams = cameras_from_reconstruction(read_model(sfm_artifact.file("sparse/0")))
    return [(c, read_rgb_float(sfm_artifact.file("images/" + c.name))) for c in cams if c.name in train]


STAGE = Stage(
    name="split",
    version="1",
    params=SplitParams,
    needs=("sfm",),
    run=run,
    summary="hold out every 8th registered view (sorted names) for evaluation",
)
