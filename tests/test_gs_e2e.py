"""--method gs end to end on the small capture: training, the exported Inria .ply, the
video and the evaluation with the same rasterizer, and resumption after kill -9."""

import json
import os
import shutil
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import ibr_cmd
from pipeline.core.config import build_config
from pipeline.core.run import run_pipeline

GS = (
    "gaussians.iterations=300",
    "gaussians.densify_from=100",
    "gaussians.densify_every=50",
    "gaussians.densify_until=250",
    "gaussians.sh_increase_every=100",
    "gaussians.opacity_reset_every=0",
)


@pytest.fixture(scope="module")
def gs_workdir(small_run, tmp_path_factory):
    photos, wd, _ = small_run
    wd2 = tmp_path_factory.mktemp("gs") / "w"
    shutil.copytree(wd, wd2)
    return photos, wd2


@pytest.mark.slow
def test_gs_trains_exports_renders_and_evaluates(gs_workdir):
    from plyfile import PlyData

    photos, wd = gs_workdir
    cfg = build_config(None, GS + ("path.duration=2", "path.fps=10"), {("run", "method"): "gs"})
    records, arts = run_pipeline(photos, wd, cfg, with_eval=True, show_progress=False)
    stages = [r.stage for r in records]
    assert "gaussians" in stages and "depth" not in stages, "gs needs no depth maps"
    info = json.loads(arts["gaussians"].file("gaussians.json").read_text())
    assert info["iterations"] == 300 and info["count"] > 1000
    ply = PlyData.read(str(wd / "out" / "gs" / "gaussians.ply"))["vertex"]
    assert len(ply.data) == info["count"] and "f_rest_44" in ply.data.dtype.names
    assert (wd / "out" / "flythrough.mp4").stat().st_size > 10_000
    metrics = json.loads((wd / "out" / "metrics.json").read_text())
    assert metrics["heldout"]["psnr"] > 23.0, metrics["heldout"]  # 25.4 dB measured; planar gets about 22


@pytest.mark.slow
def test_killed_training_resumes_from_its_checkpoint(gs_workdir, tmp_path):
    photos, base = gs_workdir
    args = [a for s in GS for a in ("--set", s)]
    wd = tmp_path / "killed"
    for stage in ("ingest", "sfm"):
        shutil.copytree(base / "cache" / stage, wd / "cache" / stage)
    env = dict(os.environ, IBR_CHECKPOINT_SECONDS="0.3")
    proc = subprocess.Popen(
        ibr_cmd("run", photos, "--workdir", wd, "--method", "gs", "--until", "gaussians", *args),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
    )
    gdir = wd / "cache" / "gaussians"
    deadline = time.time() + 300
    ckpt_step = 0
    while time.time() < deadline and proc.poll() is None:
        ckpts = list(gdir.glob(".resume-*/checkpoint.npz")) if gdir.is_dir() else []
        if ckpts:
            try:
                with np.load(ckpts[0]) as z:
                    ckpt_step = int(z["step"])
            except (OSError, ValueError, KeyError):
                pass
            if ckpt_step >= 60:
                break
        time.sleep(0.1)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert ckpt_step >= 60, "training should have written a checkpoint before the kill"
    assert not [d for d in gdir.iterdir() if not d.name.startswith(".")], "nothing published"
    cfg = build_config(None, GS, {("run", "method"): "gs"})
    _, arts = run_pipeline(photos, wd, cfg, until="gaussians", show_progress=False)
    resumed = arts["gaussians"].data["resumed_from"]
    assert 60 <= resumed < 300
    assert not list(gdir.glob(".resume-*")), "the checkpoint folder goes once the artifact is published"
    # The same key trained without interruption: the same state at the checkpoint (the
    # in-process test in test_gs_train holds resumption to bit equality), but across
    # processes torch's CPU kernels may round differently (oneDNN picks code paths by memory
    # alignment) and densification amplifies that, so compare counts and quality.
    _, ref = run_pipeline(photos, base, cfg, until="gaussians", show_progress=False)
    assert ref["gaussians"].key == arts["gaussians"].key
    from pipeline.core.registry import get_method
    from pipeline.eval.metrics import score
    from pipeline.stages.sfm import read_sfm
    from pipeline.stages.split import read_split

    sfm = read_sfm(arts["sfm"])
    views = sfm.views(read_split(arts["split"]).test)
    psnr = {}
    for name, art in (("resumed", arts), ("uninterrupted", ref)):
        renderer = get_method("gs").load_renderer(art)
        psnr[name] = np.mean([score(renderer.render(c).rgb, photo)[0] for c, photo in views])
    n_a, n_b = arts["gaussians"].data["count"], ref["gaussians"].data["count"]
    assert abs(n_a - n_b) <= 0.1 * n_b, (n_a, n_b)
    assert abs(psnr["resumed"] - psnr["uninterrupted"]) < 0.5, psnr

def test_gsplat_backend_without_cuda_is_a_clear_error(gs_workdir):
    from pipeline.core.errors import StageFailed
    from pipeline.methods.gs.rasterize import gsplat_available

    if gsplat_available():
        pytest.skip("this machine has CUDA and gsplat")
    photos, wd = gs_workdir
    cfg = build_config(None, GS + ("gaussians.backend=gsplat",), {("run", "method"): "gs"})
    with pytest.raises(StageFailed) as e:
        run_pipeline(photos, wd, cfg, until="gaussians", show_progress=False)
    assert e.value.stage == "gaussians" and e.value.exit_code == 2
    assert "needs CUDA" in str(e.value.cause)
