"""H.264 video through imageio-ffmpeg's bundled ffmpeg: streamed writing and reading."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np


class Mp4Writer:
    """Streams (H, W, 3) uint8 frames to an H.264 MP4 (yuv420p, so browsers and phones
    play it; even sizes; `crf` 0 lossless .. 51, `preset` x264's speed/size trade-off)."""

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


def read_frames(path: Path) -> tuple[dict, Iterator[np.ndarray]]:
    """(ffmpeg's metadata: size (W, H), fps, duration, codec, ...) and an iterator of
    (H, W, 3) uint8 RGB frames, decoded one at a time."""
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]

    def frames():
        for buf in reader:
            yield np.frombuffer(buf, np.uint8).reshape(h, w, 3)

    return meta, frames()
