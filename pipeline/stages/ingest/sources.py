"""What a PHOTOS argument is.

- a folder of photos (jpg, jpeg, png, tif, tiff; heic/heif when pillow-heif is installed);
- a folder holding `images/` (the sample capture's layout; `novel/` and
  `ground_truth_cameras.json` beside it are kept for evaluation);
- a COLMAP project: `images/` plus `sparse/0/` (or `sparse/`); sfm imports its model;
- a video file (mp4, mov, m4v, mkv, webm, avi), or a folder holding one video and no
  photos: its frames become the photos.

A folder with photos and videos uses the photos and says that it ignores the videos (give
the video file itself to use it); a folder with several videos and no photos is an input
error naming them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ...core.errors import InputError
from .video import VIDEO_SUFFIXES

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff"}
HEIC_SUFFIXES = {".heic", ".heif"}
MODEL_FILES = ("cameras.bin", "images.bin", "points3D.bin", "cameras.txt", "images.txt", "points3D.txt", "rigs.bin", "frames.bin")


@dataclass(frozen=True)
class Source:
    """A classified input. images: the folder of photos (None for a video). video: the
    video file, if the input is one. ignored_videos: videos beside photos, not used."""

    root: Path
    images: Path | None
    colmap_model: Path | None = None
    gt_cameras: Path | None = None
    novel: Path | None = None
    video: Path | None = None
    ignored_videos: list[Path] = field(default_factory=list)


def photo_files(folder: Path) -> list[Path]:
    """The photo files directly in `folder`, sorted by name. A photo whose name holds
    control characters, or a symbolic link that leads nowhere (or in a loop), is an input
    error naming it: later stages write names into lists one per line, and a link that
    cannot be read is not a photo anyone meant to skip."""
    suffixes = IMAGE_SUFFIXES | HEIC_SUFFIXES
    out = []
    for p in folder.iterdir():
        if p.suffix.lower() not in suffixes:
            continue
        if any(ord(ch) < 32 or ord(ch) == 127 for ch in p.name):
            raise InputError(f"photo {p.name!r} in {folder}: its name holds control characters; rename it")
        if p.is_symlink() and not p.exists():
            raise InputError(f"photo {p}: a symbolic link that leads nowhere or in a loop; remove or fix it")
        if p.is_file():
            out.append(p)
    return sorted(out, key=lambda p: p.name)


def video_files(folder: Path) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES), key=lambda p: p.name)


def find_source(path: Path) -> Source:
    """Classify a PHOTOS argument. Raises InputError when it is not a folder or a video."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"photo folder {path} does not exist")
    if path.is_file():
        if path.suffix.lower() in VIDEO_SUFFIXES:
            return Source(path.parent, None, video=path)
        raise InputError(f"{path} is neither a folder of photos nor a video ({', '.join(sorted(VIDEO_SUFFIXES))})")
    if not path.is_dir():
        raise InputError(f"{path} is not a folder of photos")
    images = path
    if (path / "images").is_dir() and not photo_files(path):
        images = path / "images"
    videos = video_files(path)
    if not photo_files(images) and videos:
        if len(videos) > 1:
            raise InputError(
                f"{path} holds {len(videos)} videos and no photos ({', '.join(v.name for v in videos[:5])}); give one video file"
            )
        return Source(path, None, video=videos[0])
    model = None
    for cand in (path / "sparse" / "0", path / "sparse"):
        if (cand / "cameras.bin").is_file() or (cand / "cameras.txt").is_file():
            model = cand
            break
    gt = path / "ground_truth_cameras.json"
    novel = path / "novel"
    return Source(
        path,
        images,
        model,
        gt if gt.is_file() else None,
        novel if (novel / "images").is_dir() and (novel / "ground_truth_cameras.json").is_file() else None,
        ignored_videos=videos,
    )
