"""video: render every frame of the path with the method's renderer and encode H.264.

Frames stream into imageio-ffmpeg's bundled ffmpeg (libx264, yuv420p, even sizes, CRF);
they are never all held in memory. Output: `flythrough.mp4`, exported to
`<workdir>/out/flythrough.mp4`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..dag import Stage, StageContext
from ..render import load_proxy, render, renderer_fingerprint
from .path import load_path

PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")


@dataclass(frozen=True)
class VideoParams:
    """crf: x264 constant rate factor (0 lossless .. 51; 18 is visually lossless).
    preset: x264 speed/size trade-off."""

    crf: int = 18
    preset: str = "medium"

    def __post_init__(self):
        if not 0 <= self.crf <= 51:
            raise ValueError("video.crf must be in 0..51")
        if self.preset not in PRESETS:
            raise ValueError(f"video.preset must be one of {', '.join(PRESETS)}")


class Mp4Writer:
    """Streams (H, W, 3) uint8 frames to an H.264 MP4 with the bundled ffmpeg."""

    def __init__(self, path: Path, width: int, height: int, fps: float, crf: int = 18, preset: str = "medium"):
        import imageio_ffmpeg

        if width % 2 or height % 2:
            raise ValueError(f"H.264 yuv420p needs even sizes, got {width}x{height}")
        self.size = (width, height)
        self._gen = imageio_ffmpeg.write_frames(
            str(path),
            (width, height),
            fps=fps,
            codec="libx264",
            pix_fmt_in="rgb24",
            pix_fmt_out="yuv420p",
            quality=None,
            macro_block_size=2,
            output_params=["-crf", str(crf), "-preset", preset, "-movflags", "+faststart"],
        )
        self._gen.send(None)

    def write(self, frame: np.ndarray) -> None:
        h, w = frame.shape[:2]
        if (w, h) != self.size:
            raise ValueError(f"frame {w}x{h} does not match the video's {self.size[0]}x{self.size[1]}")
        self._gen.send(np.ascontiguousarray(frame, dtype=np.uint8))

    def close(self) -> None:
        self._gen.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def run(ctx: StageContext) -> dict:
    p: VideoParams = ctx.params
    cams, doc = load_path(ctx.inputs["path"])
    proxy = load_proxy(ctx.proxy, ctx.inputs)
    empty = []
    with Mp4Writer(ctx.out / "flythrough.mp4", doc["width"], doc["height"], doc["fps"], p.crf, p.preset) as writer:
        for cam in ctx.progress.track(cams, "rendering frames"):
            result = render(proxy, cam)
            writer.write(result.to_uint8())
            empty.append(float(np.mean(result.alpha < 0.5)))
    mean_empty = float(np.mean(empty))
    if mean_empty > 0.3:
        ctx.warn(f"{mean_empty:.0%} of the video's pixels show no proxy (background); the path may leave the captured views")
    return {"frames": len(cams), "width": doc["width"], "height": doc["height"], "fps": doc["fps"], "empty_share": mean_empty}


STAGE = Stage(
    name="video",
    version="1",
    params=VideoParams,
    fingerprint=renderer_fingerprint,
    needs=("proxy", "path", "sfm", "split"),
    run=run,
    summary="render the path with the proxy's renderer and encode an H.264 MP4",
    exports=(("flythrough.mp4", "flythrough.mp4"),),
)
