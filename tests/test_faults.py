"""Faults at every stage (issue 19): kill -9 inside any stage, Ctrl-C and SIGTERM, a full
disk, damaged artifacts, hostile inputs and two processes on one workdir. Whatever happens,
no output a later run trusts is half written, and the next run goes on from what was
published."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from conftest import SMALL_DEPTH, ibr_cmd
from pipeline.cli import cli
from pipeline.core.cache import Cache, WorkdirLock
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline

SETS = SMALL_DEPTH + (
    "mesh.max_faces=20000", "mesh.atlas_faces=5000", "mesh.texture_size=512", "mesh.poisson_depth=7",
    "path.duration=1", "path.fps=6",
    "gaussians.iterations=80", "gaussians.densify_from=20", "gaussians.densify_until=60", "gaussians.densify_every=20",
    "mpi.references=2", "mpi.iterations=20", "mpi.planes=16", "mpi.max_size=160",
)
# the stage killed -> the method and the target of the run that computes it
KILLS = {
    "ingest": ("planar", "ingest"), "sfm": ("planar", "sfm"), "split": ("planar", "split"), "depth": ("mesh", "depth"),
    "planar": ("planar", "planar"), "mesh": ("mesh", "mesh"), "ldi": ("ldi", "ldi"), "gaussians": ("gs", "gaussians"),
    "mpi": ("mpi", "mpi"),
    "fit": ("planar", "fit"), "path": ("planar", "path"), "video": ("planar", "video"), "evaluate": ("planar", "evaluate"),
}
PAUSE_S = 2.0  # IBR_FAULT_PAUSE: the files are written, not yet published


def _sets_args():
    return sum((["--set", s] for s in SETS), [])


@pytest.fixture(scope="module")
def base(small_run, tmp_path_factory):
    """Every stage of every method computed once on the small capture: (photos, workdir,
    {method: {stage: (key, seconds)}})."""
    photos, wd0, _ = small_run
    wd = tmp_path_factory.mktemp("faults") / "base"
    shutil.copytree(wd0, wd)
    done = {}
    for m in ("planar", "mesh", "ldi", "gs", "mpi"):
        records, _ = run_pipeline(photos, wd, build_config(None, SETS, {("run", "method"): m}), with_eval=True, show_progress=False)
        done[m] = {r.stage: (r.key, r.seconds) for r in records}
    return photos, wd, done


def _children(pid: int) -> list[str]:
    return subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()


def _no_temporaries(wd: Path) -> list[Path]:
    return [p for p in (wd / "cache").glob("*/.tmp-*")]


@pytest.mark.slow
@pytest.mark.parametrize("stage", list(KILLS))
def test_kill_9_inside_a_stage_then_the_next_run_goes_on(stage, base, tmp_path):
    photos, wd0, done = base
    method, target = KILLS[stage]
    key, seconds = done[method][stage]
    wd = tmp_path / "w"
    shutil.copytree(wd0, wd)
    Cache(wd).remove(stage)
    args = ibr_cmd("run", photos, "--workdir", wd, "--method", method, "--until", target, *_sets_args())
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "IBR_FAULT_PAUSE": f"{stage}:{PAUSE_S}"})
    stage_dir = wd / "cache" / stage
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None and not list(stage_dir.glob(".tmp-*")):
        time.sleep(0.01)
    assert proc.poll() is None, "the run ended before the stage started"
    rng = np.random.default_rng(sorted(KILLS).index(stage))
    time.sleep(float(rng.uniform(0.0, seconds + 0.8 * PAUSE_S)))  # somewhere in its work or before its publish
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    state, _ = Cache(wd).verify(stage, key, deep=True)
    assert state in ("missing", "ok"), f"after the kill the {stage} artifact is {state}: a half-written output is trusted"
    res = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads((wd / "out" / "run.json").read_text())
    computed = {s["stage"] for s in doc["stages"] if s["computed"]}
    assert computed <= {stage}, f"only the killed stage is computed again, not {computed - {stage}}"
    assert {s["stage"]: s["key"] for s in doc["stages"]}[stage] == key, "the same key as an uninterrupted run"
    assert Cache(wd).verify(stage, key, deep=True)[0] == "ok"
    assert not _no_temporaries(wd), "stale temporaries of the killed run are cleaned up"


@pytest.mark.slow
def test_sigterm_during_training_keeps_the_checkpoint_and_says_so(base, tmp_path):
    photos, wd0, _ = base
    wd = tmp_path / "w"
    shutil.copytree(wd0, wd)
    Cache(wd).remove("gaussians")
    sets = sum((["--set", s] for s in SETS if not s.startswith("gaussians.iterations")), []) + ["--set", "gaussians.iterations=3000"]
    env = {**os.environ, "IBR_CHECKPOINT_SECONDS": "0.5"}
    proc = subprocess.Popen(ibr_cmd("run", photos, "--workdir", wd, "--method", "gs", "--until", "gaussians", *sets),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    gdir = wd / "cache" / "gaussians"
    deadline = time.time() + 180
    while time.time() < deadline and not list(gdir.glob(".resume-*/checkpoint.npz")):
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err[-1500:]
    text = " ".join(err.split())
    assert "interrupted by SIGTERM during stage gaussians" in text and "run the same command again to resume" in text
    assert "Aborted" not in err and "stack trace" not in err.lower() and "@ 0x" not in err, "no native stack trace"
    assert list(gdir.glob(".resume-*/checkpoint.npz")), "training keeps its last checkpoint"
    assert not [d for d in gdir.iterdir() if not d.name.startswith(".")], "nothing published"
    with WorkdirLock(wd):  # released
        pass


@pytest.mark.slow
def test_ctrl_c_during_sfm_stops_its_child_and_exits_130(small_capture, tmp_path):
    wd = tmp_path / "w"
    # the child stays alive after its work until the signal comes (a fast machine maps the
    # small capture in a few seconds)
    # SIGINT at its default, as in a terminal's foreground job: a shell starts background
    # jobs (a CI runner may be one) with SIGINT ignored, and Python then never raises
    # KeyboardInterrupt
    proc = subprocess.Popen(ibr_cmd("run", small_capture, "--workdir", wd, "--until", "sfm"), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "IBR_CHILD_PAUSE": "sfm:120"},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    sfm_dir = wd / "cache" / "sfm"
    deadline = time.time() + 120
    while time.time() < deadline and not list(sfm_dir.glob(".tmp-*/.work/database.db")):
        time.sleep(0.05)
    time.sleep(1.0)
    children = _children(proc.pid)
    assert children, "sfm runs in a child process"
    proc.send_signal(signal.SIGINT)  # to the parent only: it must stop its child itself
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-1500:]
    assert "interrupted by Ctrl-C during stage sfm" in " ".join(err.split())
    time.sleep(0.5)
    assert not [c for c in children if Path(f"/proc/{c}").exists()], "the stage's child process is gone"
    assert not [d for d in sfm_dir.iterdir() if not d.name.startswith(".")]
    with WorkdirLock(wd):
        pass


# -- a full disk ----------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    """A 24 MB tmpfs, where the tests run as root (as on CI)."""
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("mounting a small filesystem needs root")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=24m", "tmpfs", str(mnt)], capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


@pytest.mark.slow
def test_a_full_disk_is_an_input_error_and_the_run_goes_on_after_space_is_freed(small_disk, small_run):
    photos, wd0, _ = small_run
    wd = small_disk / "w"
    shutil.copytree(wd0, wd)  # ingest and sfm already there, a few MB
    run_pipeline(photos, wd, build_config(None, SETS, {}), until="split", show_progress=False)
    filler = small_disk / "filler"
    free = shutil.disk_usage(small_disk).free
    filler.write_bytes(b"\0" * max(0, free - 4 * 2**20))  # leave about 4 MB: too little for the depth maps
    args = ["run", str(photos), "--workdir", str(wd), "--method", "mesh", *_sets_args()]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 2, res.output
    text = " ".join(res.output.split())
    assert "no space left" in text and "depth" in text and str(wd / "cache") in text
    assert not _no_temporaries(wd) and not (wd / "cache" / "depth").exists() or not [
        d for d in (wd / "cache" / "depth").iterdir() if not d.name.startswith(".")
    ]
    with WorkdirLock(wd):
        pass
    filler.unlink()
    subprocess.run(["mount", "-o", "remount,size=400m", str(small_disk)], check=True)
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    doc = json.loads((wd / "out" / "run.json").read_text())
    assert {s["stage"]: s["computed"] for s in doc["stages"]}["sfm"] is False, "goes on from the last published artifact"


@pytest.mark.slow
def test_native_code_that_dies_becomes_a_clear_error(small_run, tmp_path, monkeypatch):
    """A stage whose child process is killed (as COLMAP aborting on a failed write) is
    reported as an error of that stage, exit 1, with nothing published."""
    photos, wd0, _ = small_run
    wd = tmp_path / "w"
    shutil.copytree(wd0, wd)
    Cache(wd).remove("sfm")
    proc = subprocess.Popen(ibr_cmd("run", photos, "--workdir", wd, "--until", "sfm"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "IBR_CHILD_PAUSE": "sfm:120"})  # alive until the signal, however fast the machine
    deadline = time.time() + 120
    child = []
    while time.time() < deadline and not child:
        child = _children(proc.pid)
        time.sleep(0.05)
    time.sleep(1.0)
    os.kill(int(child[0]), signal.SIGABRT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 1, err[-1500:]
    assert "sfm" in err and "SIGABRT" in err and "nothing was published" in " ".join(err.split())
    assert not [d for d in (wd / "cache" / "sfm").iterdir() if not d.name.startswith(".")]


# -- damaged artifacts ------------------------------------------------------------------------


def test_a_truncated_artifact_is_found_by_run_and_a_replaced_one_by_verify(small_run, tmp_path):
    photos, wd0, _ = small_run
    wd = tmp_path / "w"
    shutil.copytree(wd0, wd)
    cache = Cache(wd)
    split = next(a for a in cache.entries() if a.stage == "split") if any(a.stage == "split" for a in cache.entries()) else None
    run_pipeline(photos, wd, build_config(None, (), {}), until="split", show_progress=False)
    split = next(a for a in cache.entries() if a.stage == "split")
    f = split.file("split.json")
    text = f.read_text()
    f.write_text(text[: len(text) // 2])  # truncated
    records, _ = run_pipeline(photos, wd, build_config(None, (), {}), until="split", show_progress=False)
    assert {r.stage: r.computed for r in records}["split"], "a truncated file is found before it is used"
    rec = json.loads(split.file("artifact.json").read_text())["files"][0]
    good = f.read_bytes()
    f.write_bytes(good.replace(b"view_001", b"view_00X"))  # same size, other content, the old time
    os.utime(f, ns=(rec["mtime_ns"], rec["mtime_ns"]))
    records, _ = run_pipeline(photos, wd, build_config(None, (), {}), until="split", show_progress=False)
    assert not {r.stage: r.computed for r in records}["split"], "the cheap check trusts size and time"
    records, _ = run_pipeline(photos, wd, build_config(None, (), {}), until="split", show_progress=False, verify=True)
    assert {r.stage: r.computed for r in records}["split"], "--verify re-hashes and finds it"
    assert json.loads(f.read_text())["train"][0] == "view_001.png"


# -- hostile or broken inputs ---------------------------------------------------------------


def _photos(folder: Path, n: int = 3) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"p{i}.png"), np.random.default_rng(i).integers(0, 255, (48, 64, 3), np.uint8))
    return folder


def _run_exit(args) -> tuple[int, str]:
    res = CliRunner().invoke(cli, [str(a) for a in args])
    return res.exit_code, " ".join(res.output.split())


def _only_workdir_written(parent: Path, allowed: set[str]) -> None:
    assert {p.name for p in parent.iterdir()} <= allowed, sorted(p.name for p in parent.iterdir())


def test_a_decompression_bomb_is_refused_by_name(tmp_path):
    from PIL import Image

    photos = _photos(tmp_path / "p")
    Image.new("1", (20_000, 20_000)).save(photos / "bomb.png")  # 400 megapixels in a few kB
    code, text = _run_exit(["run", photos, "--workdir", tmp_path / "w", "--until", "ingest"])
    assert code == 2 and "bomb.png" in text and "decompression bomb" in text
    _only_workdir_written(tmp_path, {"p", "w"})


def test_a_symlink_loop_and_control_characters_in_names_are_refused(tmp_path):
    photos = _photos(tmp_path / "p")
    (photos / "loop.jpg").symlink_to(photos / "loop.jpg")
    code, text = _run_exit(["run", photos, "--workdir", tmp_path / "w", "--until", "ingest"])
    assert code == 2 and "loop.jpg" in text and "symbolic link" in text
    (photos / "loop.jpg").unlink()
    cv2.imwrite(str(photos / "bad\nname.png"), np.zeros((8, 8, 3), np.uint8))
    code, text = _run_exit(["run", photos, "--workdir", tmp_path / "w2", "--until", "ingest"])
    assert code == 2 and "control characters" in text and "bad\\nname.png" in text
    _only_workdir_written(tmp_path, {"p", "w", "w2"})


@pytest.mark.parametrize("damage", ["nan_pose", "points_mismatch", "escaping_name"])
def test_a_colmap_project_that_cannot_be_right_is_refused(damage, small_run, tmp_path):
    import struct

    import pycolmap

    photos, wd0, _ = small_run
    key = json.loads((wd0 / "out" / "run.json").read_text())["stages"][1]["key"]
    project = tmp_path / "project"
    shutil.copytree(photos / "images", project / "images")
    model = project / "sparse" / "0"
    shutil.copytree(Cache(wd0).path("sfm", key) / "raw_sparse" / "0", model)
    rec = pycolmap.Reconstruction(str(model))
    if damage == "nan_pose":
        image = next(iter(rec.images.values()))
        pose = image.cam_from_world()
        pose.translation = np.array([np.nan, 0.0, 0.0])
        image.frame.rig_from_world = pose
        rec.write_binary(str(model))
        expect = "not finite"
    elif damage == "escaping_name":
        next(iter(rec.images.values())).name = "../outside.png"
        rec.write_binary(str(model))
        expect = "not a path inside images/"
    else:
        b = bytearray((model / "points3D.bin").read_bytes())
        struct.pack_into("<I", b, 8 + 8 + 24 + 3 + 8 + 8, 9999)  # the first track's first image id
        (model / "points3D.bin").write_bytes(b)
        expect = "cannot be read"
    code, text = _run_exit(["run", project, "--workdir", tmp_path / "w", "--until", "sfm"])
    assert code == 2 and "COLMAP model" in text and expect in text, text
    _only_workdir_written(tmp_path, {"project", "w"})


@pytest.mark.parametrize("bad", ["nan", "huge", "negative_fov"])
def test_a_broken_camera_path_file_is_refused(bad, small_run, tmp_path):
    photos, wd0, _ = small_run
    wd = tmp_path / "w"
    shutil.copytree(wd0, wd)
    m = np.eye(4).tolist()
    frames = [{"camera_to_world": m, "fov": 50.0}, {"camera_to_world": m, "fov": 50.0}]
    if bad == "nan":
        frames[1]["camera_to_world"] = [[float("nan")] * 4] * 4
    elif bad == "huge":
        frames[1]["camera_to_world"] = [[1, 0, 0, 1e12], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    else:
        frames[1]["fov"] = -10.0
    f = tmp_path / "path.json"
    f.write_text(json.dumps({"keyframes": frames}).replace("NaN", "NaN"))
    code, text = _run_exit(["run", photos, "--workdir", wd, "--method", "planar", "--until", "path", "--set", 'path.kind="file"', "--set", f'path.file="{f}"'])
    assert code == 2 and "path file" in text, text


@pytest.mark.parametrize(
    "jobs, message",
    [
        ('[[jobs]]\nname = "a"\nphotos = "p"\nworkdir = "/tmp/elsewhere"\n', "outside workdir_root"),
        ('[[jobs]]\nname = "a"\nphotos = "p"\nworkdir = "root/same"\n\n[[jobs]]\nname = "b"\nphotos = "p"\nworkdir = "root/same"\n', "also the workdir of job 'a'"),
    ],
)
def test_a_batch_file_whose_workdirs_escape_or_collide_is_refused(jobs, message, tmp_path):
    f = tmp_path / "batch.toml"
    f.write_text(f'[defaults]\nworkdir_root = "root"\n\n{jobs}')
    code, text = _run_exit(["batch", f])
    assert code == 2 and message in text, text


def test_a_toml_config_with_the_wrong_types_is_refused(tmp_path):
    photos = _photos(tmp_path / "p")
    cfg = tmp_path / "bad.toml"
    cfg.write_text('[sfm]\nmax_features = "many"\n')
    code, text = _run_exit(["run", photos, "--workdir", tmp_path / "w", "--config", cfg])
    assert code == 2 and "sfm.max_features = 'many'" in text
    cfg.write_text("sfm = 3\n")
    code, text = _run_exit(["run", photos, "--workdir", tmp_path / "w", "--config", cfg])
    assert code == 2 and "[sfm] must be a table" in text
    assert not (tmp_path / "w").exists()


# -- two processes, one workdir -------------------------------------------------------------


@pytest.mark.slow
def test_a_batch_on_a_workdir_in_use_waits_for_it(small_run, tmp_path):
    photos, wd0, _ = small_run
    root = tmp_path / "root"
    wd = root / "shared"
    shutil.copytree(wd0, wd)
    env = {**os.environ, "IBR_FAULT_PAUSE": "planar:4"}
    run = subprocess.Popen(ibr_cmd("run", photos, "--workdir", wd, "--method", "planar", *_sets_args()),
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 60
    while time.time() < deadline and not list((wd / "cache" / "planar").glob(".tmp-*")):
        time.sleep(0.05)
    batch = tmp_path / "batch.toml"
    sets = ", ".join(f'"{s.split("=")[0]}" = {s.split("=")[1]}' for s in SETS)
    batch.write_text(f'[defaults]\nworkdir_root = "{root}"\nmethods = ["planar"]\neval = false\nset = {{ {sets} }}\n\n'
                     f'[[jobs]]\nname = "shared"\nphotos = "{photos}"\n')
    t0 = time.time()
    res = subprocess.run(ibr_cmd("batch", batch, "--workers", "1"), capture_output=True, text=True, timeout=600)
    assert run.wait(timeout=120) == 0
    assert res.returncode == 0, res.stderr[-1500:]
    doc = json.loads((root / "batch.json").read_text())["jobs"][0]
    assert doc["status"] == "done" and doc["methods"]["planar"]["computed"] == [], "it waited, then found everything done"
    for a in Cache(wd).entries():
        assert Cache(wd).verify(a.stage, a.key, deep=True)[0] == "ok"
