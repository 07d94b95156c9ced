"""Frames of a video as photos: spread evenly in time, each the sharpest of its window.

Without a count, it follows the video's length (FRAMES_PER_SECOND) and how far the view
moves: a first pass over small grey copies sums the dominant shift between frames (phase
correlation), and a camera that sweeps fast gets a frame every MAX_MOTION_PER_FRAME of the
image's width, so that consecutive frames still overlap enough to be matched.

The video is cut into `count` windows of equal length (in frames); in each, up to
CANDIDATES_PER_WINDOW frames evenly spaced are decoded at full size and the one with the
largest variance of the Laplacian (on a grey copy at most SHARPNESS_SIZE pixels long) is
kept, so motion blur is avoided where a sharper frame is near. ffmpeg decodes every frame
anyway (inter-coded video), but only the candidates cross the pipe. It applies the
container's rotation (a portrait phone video gives portrait frames). Frames are returned
in capture order.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ...core.errors import InputError

VIDEO_SUFFIXES = {".mp4", ".mov", ".m4v", ".mkv", ".webm", ".avi"}
CANDIDATES_PER_WINDOW = 6
SHARPNESS_SIZE = 640
FRAMES_PER_SECOND = 2.5  # of video, when the count is not given
MAX_MOTION_PER_FRAME = 0.1  # of the image's width: the view's shift between chosen frames, at most (when the count is not given)
MIN_AUTO_FRAMES, MAX_AUTO_FRAMES = 12, 150
MOTION_SIZE = 160  # px, the longest side of the grey copies the motion is measured on
MOTION_FPS = 10.0  # at most this many frames a second are compared for the motion


@dataclass(frozen=True)
class VideoFrame:
    """index: frame number in the video (0-based); time: seconds; rgb: (H, W, 3) uint8;
    sharpness: variance of the Laplacian of its grey copy."""

    index: int
    time: float
    rgb: np.ndarray
    sharpness: float


def _ffmpeg_reason(e: Exception) -> str:
    """The last line of what ffmpeg (through imageio-ffmpeg) said, or the error's type."""
    text = str(e).strip()
    return text.splitlines()[-1] if text else type(e).__name__


def probe(path: Path) -> dict:
    """imageio-ffmpeg's header of a video: size (W, H) after rotation, fps, duration (s),
    rotate. InputError naming the file when ffmpeg cannot read it."""
    import imageio_ffmpeg

    try:
        gen = imageio_ffmpeg.read_frames(str(path))
        meta = next(gen)
        gen.close()
    except (OSError, RuntimeError, StopIteration, ValueError, IndexError, AttributeError) as e:
        raise InputError(f"video {path}: ffmpeg cannot decode it ({_ffmpeg_reason(e)})") from None
    return meta


def auto_count(duration: float, total: int, motion: float = 0.0) -> int:
    """Frames to take from a video of `duration` seconds and `total` frames whose view
    moves by `motion` image widths in all (image_motion)."""
    wanted = max(round(FRAMES_PER_SECOND * duration), int(np.ceil(motion / MAX_MOTION_PER_FRAME)))
    return int(min(total, max(MIN_AUTO_FRAMES, min(MAX_AUTO_FRAMES, wanted))))


def image_motion(path: Path, meta: dict) -> float:
    """How far the view moves over the video, in image widths: the sum over consecutive
    frames (at most MOTION_FPS a second, grey, MOTION_SIZE px long) of the length of their
    dominant shift (phase correlation)."""
    import imageio_ffmpeg

    fps = float(meta.get("fps") or 0)
    step = max(1, int(round(fps / MOTION_FPS))) if fps > 0 else 1
    w, h = meta["size"]
    s = min(1.0, MOTION_SIZE / max(w, h))
    sw, sh = max(8, round(w * s) // 2 * 2), max(8, round(h * s) // 2 * 2)
    window = cv2.createHanningWindow((sw, sh), cv2.CV_64F)  # no spurious shift from the frame's edges
    total, prev = 0.0, None
    try:
        gen = imageio_ffmpeg.read_frames(
            str(path), pix_fmt="gray", bpp=1, output_params=["-vf", f"select=not(mod(n\\,{step})),scale={sw}:{sh}", "-fps_mode", "passthrough"]
        )
        next(gen)
        for buf in gen:
            grey = np.frombuffer(buf, np.uint8).reshape(sh, sw).astype(np.float64)
            if prev is not None:
                (dx, dy), _ = cv2.phaseCorrelate(prev, grey, window)
                total += float(np.hypot(dx, dy)) / sw
            prev = grey
    except (OSError, RuntimeError) as e:
        raise InputError(f"video {path}: decoding failed ({_ffmpeg_reason(e)})") from None
    return total


def sharpness(rgb: np.ndarray) -> float:
    """Variance of the Laplacian of a grey copy at most SHARPNESS_SIZE pixels long."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    s = SHARPNESS_SIZE / max(h, w)
    if s < 1:
        grey = cv2.resize(grey, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


def sharpest_frames(path: Path, count: int, progress=None):
    """Yield `count` VideoFrames (0: auto_count) of the video in capture order, each the
    sharpest candidate of its window. progress(n) is called per decoded candidate."""
    import imageio_ffmpeg

    meta = probe(path)
    fps = float(meta.get("fps") or 0)
    duration = float(meta.get("duration") or 0)
    total = int(round(fps * duration)) if fps > 0 and duration > 0 else 0
    if total < 1:
        raise InputError(f"video {path}: it has no frames (duration {duration:g} s at {fps:g} fps)")
    count = auto_count(duration, total, image_motion(path, meta)) if count <= 0 else min(count, total)
    window = total / count
    step = max(1, int(window // CANDIDATES_PER_WINDOW))
    w, h = meta["size"]
    try:
        gen = imageio_ffmpeg.read_frames(
            str(path), output_params=["-vf", f"select=not(mod(n\\,{step}))", "-fps_mode", "passthrough"]
        )
        next(gen)
        best: VideoFrame | None = None
        k = -1
        for i, buf in enumerate(gen):
            index = i * step
            win = min(count - 1, int(index / window))
            if win != k and best is not None:
                yield best
                best = None
            k = win
            rgb = np.frombuffer(buf, np.uint8).reshape(h, w, 3)
            s = sharpness(rgb)
            if best is None or s > best.sharpness:
                best = VideoFrame(index, index / fps, rgb.copy(), s)
            if progress:
                progress(1)
        if best is not None:
            yield best
    except (OSError, RuntimeError) as e:
        raise InputError(f"video {path}: decoding failed ({_ffmpeg_reason(e)})") from None
