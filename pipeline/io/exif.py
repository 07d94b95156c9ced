"""Focal lengths from EXIF, in pixels of the image as ingested.

Two sources, in this order: FocalLengthIn35mmFilm (the 35 mm equivalent, defined by the
diagonal of a 36 x 24 mm frame, as COLMAP converts it), else FocalLength in mm with the
focal-plane resolution (pixels per unit of the sensor at ExifImageWidth x Height). A
value that is zero, missing or implausible (a field of view wider than about 120 deg or
narrower than about 6 deg) gives no focal length, with the reason, so that the photo is
treated as one without EXIF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
# plausible focal lengths as a multiple of the image's longest side
MIN_FOCAL_RATIO, MAX_FOCAL_RATIO = 0.3, 10.0

EXIF_IFD = 0x8769
TAG_FOCAL_35MM = 0xA405
TAG_FOCAL_MM = 0x920A
TAG_FOCAL_PLANE_X = 0xA20E
TAG_FOCAL_PLANE_UNIT = 0xA210
TAG_EXIF_WIDTH = 0xA002
TAG_EXIF_HEIGHT = 0xA003
MM_PER_UNIT = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}  # inch, cm, mm, micrometre


@dataclass(frozen=True)
class ExifFocal:
    """focal_px: the focal length in pixels of the ingested image, or None. source:
    "35mm" or "focal_plane" where it came from. ignored: why EXIF gave none, where it
    had a focal length that could not be used ("" when it had none at all)."""

    focal_px: float | None
    source: str = ""
    ignored: str = ""


def _number(value) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) else None


def focal_from_exif(exif: dict, width: int, height: int, raw_size: tuple[int, int]) -> ExifFocal:
    """The focal length of an image of `width` x `height` pixels (as ingested) from its
    EXIF tags (a dict of the Exif IFD); raw_size: (W, H) of the decoded file before any
    rotation or downscaling, for the focal-plane resolution."""
    longest = max(width, height)
    f35 = _number(exif.get(TAG_FOCAL_35MM))
    f_mm = _number(exif.get(TAG_FOCAL_MM))
    candidates: list[tuple[float, str]] = []
    reasons = []
    if f35 is not None:
        if f35 > 0:
            candidates.append((f35 * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM, "35mm"))
        else:
            reasons.append(f"FocalLengthIn35mmFilm is {f35:g}")
    if f_mm is not None:
        xres, unit = _number(exif.get(TAG_FOCAL_PLANE_X)), exif.get(TAG_FOCAL_PLANE_UNIT, 2)
        if f_mm <= 0:
            reasons.append(f"FocalLength is {f_mm:g} mm")
        elif not xres or xres <= 0 or unit not in MM_PER_UNIT:
            reasons.append(f"FocalLength {f_mm:g} mm without a focal-plane resolution to convert it to pixels")
        else:
            sensor_w = _number(exif.get(TAG_EXIF_WIDTH)) or 0
            sensor_h = _number(exif.get(TAG_EXIF_HEIGHT)) or 0
            sensor_longest = max(sensor_w, sensor_h) or max(raw_size)
            px_per_mm = xres / MM_PER_UNIT[unit]
            candidates.append((f_mm * px_per_mm * longest / sensor_longest, "focal_plane"))
    for focal, source in candidates:
        ratio = focal / longest
        if MIN_FOCAL_RATIO <= ratio <= MAX_FOCAL_RATIO:
            return ExifFocal(focal, source)
        reasons.append(f"{source} focal length {focal:.0f} px is {ratio:.2f} x the image's longest side")
    if not candidates and not reasons:
        return ExifFocal(None)
    return ExifFocal(None, ignored="; ".join(reasons) + (f" (plausible: {MIN_FOCAL_RATIO}..{MAX_FOCAL_RATIO})" if candidates else ""))


def read_exif_focal(path: Path, width: int, height: int) -> ExifFocal:
    """focal_from_exif of an image file's EXIF (JPEG, TIFF, HEIC with pillow-heif)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            tags = {**dict(exif), **dict(exif.get_ifd(EXIF_IFD))}  # some writers put them in IFD0
            raw = im.size
    except Exception:  # noqa: BLE001 - unreadable EXIF is no EXIF
        return ExifFocal(None)
    return focal_from_exif(tags, width, height, raw)
