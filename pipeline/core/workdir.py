"""Where a run keeps its cache and outputs.

Default workdir: ``./ibr-work/<photo folder name>/`` under the current directory (never
inside the photo folder; if the current directory is inside it, beside the photo
folder instead). Override with ``--workdir``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .errors import InputError

DEFAULT_ROOT = "ibr-work"


def default_workdir(photos: Path) -> Path:
    """./ibr-work/<folder name> (or <video file stem>), never inside the photo folder."""
    photos = Path(photos).resolve()
    base = Path.cwd().resolve()
    if base == photos or photos in base.parents:
        base = photos.parent
    return base / DEFAULT_ROOT / (photos.stem if photos.is_file() else photos.name)


def check_workdir(workdir: Path, photos: Path) -> Path:
    """The resolved workdir, refused (InputError) when it is inside the photo folder, is an
    existing file, or cannot be created or written."""
    workdir = Path(workdir).resolve()
    photos = Path(photos).resolve()
    if workdir == photos or photos in workdir.parents:
        raise InputError(f"workdir {workdir} is inside the photo folder {photos}; choose another --workdir")
    if workdir.exists() and not workdir.is_dir():
        raise InputError(f"workdir {workdir} is an existing file, not a folder; choose another --workdir")
    existing = next(p for p in (workdir, *workdir.parents) if p.exists())
    if not existing.is_dir():
        raise InputError(f"workdir {workdir}: {existing} is a file, not a folder; choose another --workdir")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise InputError(f"workdir {workdir}: {existing} is not writable; choose another --workdir")
    return workdir


def is_workdir(path: Path) -> bool:
    return (Path(path) / "cache").is_dir() or (Path(path) / "out" / "run.json").is_file()


def resolve_existing(path: Path) -> Path:
    """A workdir given directly, or the default workdir of a photo folder."""
    path = Path(path)
    if is_workdir(path):
        return path
    if path.is_dir():
        cand = default_workdir(path)
        if is_workdir(cand):
            return cand
    raise InputError(f"{path} is not an ibr workdir (no cache/ or out/run.json), nor a photo folder with one")


def last_run(workdir: Path) -> dict | None:
    p = Path(workdir) / "out" / "run.json"
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None
