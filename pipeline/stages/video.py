"""video: render every frame of the path with the method's renderer and encode H.264.

Frames stream into imageio-ffmpeg's bundled ffmpeg (libx264, yuv420p, even sizes, CRF);
they are never all held in memory. Output: `flythrough.mp4`, exported to
`<workdir>/out/flythrough.mp4`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..core.params import Params, param
from ..core.stage import RENDERER, Stage, StageContext, renderer_fingerprint
from ..io.video import Mp4Writer
from .ingest import read_manifest
from .path import load_path

X264Preset = Literal["ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow"]


@dataclass(frozen=True)
class VideoParams(Params):
    crf: int = param(18, "x264 constant rate factor: 0 lossless .. 51; 18 is visually lossless", ge=0, le=51)
    preset: X264Preset = param("medium", "x264 speed / size trade-off")


def run(ctx: StageContext) -> dict:
    p: VideoParams = ctx.params
    cams, doc = load_path(ctx.inputs["path"])
    renderer = ctx.renderer()
    empty = []
    with Mp4Writer(ctx.out / "flythrough.mp4", doc["width"], doc["height"], doc["fps"], p.crf, p.preset) as writer:
        for cam in ctx.progress.track(cams, "rendering frames"):
            result = renderer.render(cam)
            writer.write(result.to_uint8())
            empty.append(float(np.mean(result.alpha < 0.5)))
    mean_empty = float(np.mean(empty))
    # on a plain background (an object on a sheet) most of every frame is background
    if mean_empty > 0.3 and read_manifest(ctx.inputs["ingest"]).background is None:
        ctx.warn(f"{mean_empty:.0%} of the video's pixels show no proxy (background); the path may leave the captured views")
    return {"frames": len(cams), "width": doc["width"], "height": doc["height"], "fps": doc["fps"], "empty_share": mean_empty}


STAGE = Stage(
    name="video",
    version="1",
    params=VideoParams,
    fingerprint=renderer_fingerprint,
    needs=(RENDERER, "path", "ingest"),
    run=run,
    summary="render the path with the method's renderer and encode an H.264 MP4",
    exports=(("flythrough.mp4", "flythrough.mp4"),),
)
