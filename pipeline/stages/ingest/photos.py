"""Decoding photos and storing them for the later stages.

A photo is stored as its original bytes when nothing needs converting: a JPEG or PNG of
8-bit RGB or grey, no EXIF rotation to apply, no downscaling. Anything else (16-bit,
palette or alpha images, EXIF-rotated photos, TIFF, HEIC, downscaled photos) is decoded
to 8-bit RGB and written again: as PNG when the source was lossless (PNG, TIFF), as a
high-quality JPEG when it was lossy (JPEG, HEIC), so the stored photos stay about the size
of the input files.

A photo with an alpha channel (a cut-out: an object with its background removed) is stored
composited over white, as a viewer shows it, and its alpha is kept beside it as a mask
(`decode_photo`): the Gaussians train on random backgrounds behind it, and SfM ignores
features outside it.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from PIL import Image, ImageOps

from ...core.errors import InputError

Image.MAX_IMAGE_PIXELS = None  # plan_storage applies its own limit, with a message that names the file

KEEPABLE = {".jpg": ".jpg", ".jpeg": ".jpeg", ".png": ".png"}
MAX_PIXELS = 250_000_000  # a photo larger than this is refused (a decompression bomb, not a photo)
LOSSLESS = {".png", ".tif", ".tiff"}
ORIENTATION_TAG = 0x0112
ALPHA_BACKGROUND = 255  # photos with alpha are stored composited over white
ALPHA_MODES = ("RGBA", "LA", "PA", "RGBa", "La")  # Pillow modes with an alpha channel


@dataclass(frozen=True)
class StoredPhoto:
    """A photo as stored: its file name, size (after downscaling) and original size in
    pixels (after EXIF rotation), whether the file holds the original bytes, and its
    alpha at the stored size ((H, W) uint8; None: opaque)."""

    name: str
    width: int
    height: int
    source_width: int
    source_height: int
    original_bytes: bool
    alpha: np.ndarray | None = None


def decode_rgb8(path: Path, apply_exif: bool = True) -> np.ndarray:
    """Decode any supported photo to an (H, W, 3) uint8 RGB array.

    EXIF orientation is applied; 16-bit data is scaled (x / 257), grayscale is
    replicated, alpha is composited over white (ALPHA_BACKGROUND), palettes are
    expanded. Raises ValueError/OSError on unreadable files.
    """
    return decode_photo(path, apply_exif)[0]


def _opaque_none(alpha: np.ndarray) -> np.ndarray | None:
    return None if alpha.min() == 255 else alpha


def decode_photo(path: Path, apply_exif: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """One decoding of a photo: its (H, W, 3) uint8 RGB as decode_rgb8 gives it, and its
    (H, W) uint8 alpha (255: opaque), or None when it has no alpha channel or is opaque
    everywhere."""
    if path.suffix.lower() in (".png", ".tif", ".tiff"):
        # Pillow truncates 16-bit RGB; OpenCV keeps it. (PNG/TIFF orientation tags are rare.)
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
        if raw is not None and raw.dtype == np.uint16 and raw.ndim == 3:
            rgb = cv2.cvtColor(raw[..., :3], cv2.COLOR_BGR2RGB).astype(np.float32) / 257.0
            alpha = None
            if raw.shape[2] == 4:
                a = raw[..., 3:].astype(np.float32) / 65535.0
                rgb = rgb * a + ALPHA_BACKGROUND * (1.0 - a)
                alpha = _opaque_none(np.round(raw[..., 3].astype(np.float32) / 257.0).astype(np.uint8))
            return np.clip(np.round(rgb), 0, 255).astype(np.uint8), alpha
    with Image.open(path) as im:
        im.load()
        if apply_exif:
            im = ImageOps.exif_transpose(im)
        if im.mode in ("I;16", "I;16B", "I;16L", "I"):
            a = np.asarray(im, dtype=np.float64)
            peak = 65535.0 if im.mode.startswith("I;16") or a.max() > 255 else 255.0
            g = np.clip(np.round(a * 255.0 / peak), 0, 255).astype(np.uint8)
            return np.repeat(g[..., None], 3, axis=2), None
        if im.mode == "F":
            a = np.asarray(im, dtype=np.float64)
            g = np.clip(np.round(a * (255.0 if a.max() <= 1.0 else 1.0)), 0, 255).astype(np.uint8)
            return np.repeat(g[..., None], 3, axis=2), None
        alpha = None
        if im.mode in ALPHA_MODES or (im.mode == "P" and "transparency" in im.info):
            im = im.convert("RGBA")
            alpha = _opaque_none(np.asarray(im, dtype=np.uint8)[..., 3].copy())
            white = Image.new("RGBA", im.size, (ALPHA_BACKGROUND,) * 3 + (255,))
            im = Image.alpha_composite(white, im)
        if im.mode != "RGB":
            im = im.convert("RGB")
        return np.asarray(im, dtype=np.uint8).copy(), alpha


def resize_longest(img: np.ndarray, max_size: int) -> np.ndarray:
    h, w = img.shape[:2]
    if max_size <= 0 or max(h, w) <= max_size:
        return img
    s = max_size / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def write_image(path: Path, rgb: np.ndarray, jpeg_quality: int = 95) -> None:
    """(H, W, 3) uint8 RGB to a .png (fast compression) or .jpg (the given quality)."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_PNG_COMPRESSION, 1] if path.suffix == ".png" else [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality]
    if not cv2.imwrite(str(path), bgr, params):
        raise OSError(f"could not write {path}")


def write_mask(path: Path, alpha: np.ndarray) -> None:
    """(H, W) uint8 mask to a PNG, making its folder."""
    path.parent.mkdir(exist_ok=True)
    if not cv2.imwrite(str(path), alpha, [cv2.IMWRITE_PNG_COMPRESSION, 1]):
        raise OSError(f"could not write {path}")


@dataclass(frozen=True)
class StoragePlan:
    """How a photo will be stored: as its bytes (`keep`) or converted, the file suffix,
    and its size (W, H) after EXIF rotation."""

    keep: bool
    suffix: str
    size: tuple[int, int]


def _png_is_8bit_rgb_or_grey(path: Path) -> bool:
    """From the PNG header (IHDR): bit depth 8 and colour type grey (0) or RGB (2).
    Pillow reports a 16-bit RGB PNG as mode "RGB" (it truncates), so it cannot tell."""
    with open(path, "rb") as f:
        head = f.read(26)
    return len(head) == 26 and head[12:16] == b"IHDR" and head[24] == 8 and head[25] in (0, 2)


def plan_storage(path: Path, apply_exif: bool, max_size: int) -> StoragePlan:
    """Whether the file can be stored as it is (see the module docstring). Reads the
    header, and decodes the stream of a keepable file (a JPEG at 1/8 scale) so that a
    truncated file is found here. Raises OSError/ValueError for unreadable files and
    InputError for images over MAX_PIXELS."""
    with Image.open(path) as im:
        size = im.size
        if size[0] * size[1] > MAX_PIXELS:
            raise InputError(
                f"photo {path}: {size[0]}x{size[1]} is {size[0] * size[1] / 1e6:.0f} megapixels, over the limit of "
                f"{MAX_PIXELS / 1e6:.0f} (a decompression bomb?); remove it"
            )
        orientation = im.getexif().get(ORIENTATION_TAG, 1) if apply_exif else 1
        if orientation in (5, 6, 7, 8):
            size = size[::-1]
        keep = (
            path.suffix.lower() in KEEPABLE
            and im.format in ("JPEG", "PNG")
            and im.mode in ("RGB", "L")
            and "transparency" not in im.info
            and orientation in (None, 1)
            and (max_size <= 0 or max(size) <= max_size)
            and (im.format != "PNG" or _png_is_8bit_rgb_or_grey(path))
        )
        if keep:
            if im.format == "JPEG":
                im.draft("RGB", (max(1, size[0] // 8), max(1, size[1] // 8)))
            im.load()
    if keep:
        return StoragePlan(True, KEEPABLE[path.suffix.lower()], size)
    return StoragePlan(False, ".png" if path.suffix.lower() in LOSSLESS else ".jpg", size)


def store_photo(path: Path, target: Path, plan: StoragePlan, max_size: int, jpeg_quality: int, apply_exif: bool = True) -> StoredPhoto:
    """Store one photo at `target` (whose suffix is plan.suffix) as `plan` says. Raises
    OSError/ValueError (from the decoders) for unreadable files."""
    if plan.keep:
        shutil.copyfile(path, target)
        w, h = plan.size
        return StoredPhoto(target.name, w, h, w, h, True)
    rgb, alpha = decode_photo(path, apply_exif=apply_exif)
    h0, w0 = rgb.shape[:2]
    rgb = resize_longest(rgb, max_size)
    write_image(target, rgb, jpeg_quality)
    if alpha is not None:
        alpha = resize_longest(alpha, max_size)
    return StoredPhoto(target.name, int(rgb.shape[1]), int(rgb.shape[0]), int(w0), int(h0), False, alpha)
