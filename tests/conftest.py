"""Shared fixtures: small synthetic captures, made once per test session."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED_DATA = ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def small_capture(tmp_path_factory) -> Path:
    """12 views at 320x240 with 3 novel views: enough for SfM, fast to reconstruct."""
    from sample_data_gen import generate

    out = tmp_path_factory.mktemp("small") / "capture"
    generate(out, views=12, novel=3, width=320, height=240, seed=0)
    return out


@pytest.fixture(scope="session")
def small_run(small_capture, tmp_path_factory):
    """The small capture run through sfm once: (photos, workdir, records)."""
    from pipeline.core.config import build_config
    from pipeline.core.run import run_pipeline

    wd = tmp_path_factory.mktemp("small_run") / "work"
    records, _ = run_pipeline(small_capture, wd, build_config(None, (), {}), until="sfm", show_progress=False)
    return small_capture, wd, records


SMALL_DEPTH = ("depth.scale=0.5", "depth.num_depths=48")


@pytest.fixture(scope="session")
def small_depth_run(small_run, tmp_path_factory):
    """The small run with depth maps (at half resolution, SMALL_DEPTH): (photos, workdir)."""
    import shutil

    from pipeline.core.config import build_config
    from pipeline.core.run import run_pipeline

    photos, wd, _ = small_run
    wd2 = tmp_path_factory.mktemp("small_depth") / "w"
    shutil.copytree(wd, wd2)
    run_pipeline(photos, wd2, build_config(None, SMALL_DEPTH, {}), until="depth", show_progress=False)
    return photos, wd2


def ibr_cmd(*args) -> list[str]:
    """The ibr CLI as a subprocess command line in this environment."""
    return [sys.executable, "-m", "pipeline.cli", *map(str, args)]


def shared_dataset(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real capture {name} not available: {path} is absent (it lives in ../shared/data beside the project)")
    return path


os.environ.setdefault("PYTHONUNBUFFERED", "1")
