"""Methods are declarations: a method registered here, in the tests, runs through the shared
video and evaluate stages without any other file knowing it; and every registered
method's renderer keeps the one contract (shapes, dtypes, ranges, depth where covered)."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest
from click.testing import CliRunner

from conftest import SMALL_DEPTH
from pipeline.cli import cli
from pipeline.core import registry
from pipeline.core.config import build_config
from pipeline.core.params import Params, param
from pipeline.core.run import run_pipeline
from pipeline.core.stage import Method, Stage, StageContext
from pipeline.geometry.camera import Camera
from pipeline.render import BACKGROUND, RenderResult


# -- a small extra method: the SfM points splatted as squares ---------------------------


@dataclass(frozen=True)
class PointsParams(Params):
    point_size: float = param(3.0, "side of each point's square splat in pixels", gt=0)


def run_points(ctx: StageContext) -> dict:
    from pipeline.stages.sfm import read_sfm

    xyz, rgb, _ = read_sfm(ctx.inputs["sfm"]).points
    np.savez(ctx.out / "points.npz", xyz=xyz, rgb=rgb)
    return {"points": int(len(xyz))}


POINTS_STAGE = Stage("points", "1", PointsParams, ("sfm",), run_points, "the SfM points as the proxy")


class PointSplatRenderer:
    """xyz (N, 3) world points, rgb (N, 3) uint8, drawn as z-buffered squares."""

    def __init__(self, xyz: np.ndarray, rgb: np.ndarray, size: float):
        self.xyz, self.rgb, self.size = xyz, rgb.astype(np.float32) / 255.0, size

    def render(self, camera: Camera) -> RenderResult:
        H, W = camera.height, camera.width
        rgb = np.broadcast_to(BACKGROUND, (H, W, 3)).copy()
        depth = np.full((H, W), np.inf, np.float32)
        uv, z = camera.project(self.xyz)
        h = int(self.size // 2)
        for k in np.argsort(-z):  # far to near: the nearest is drawn last
            if not camera.in_frame(uv[k : k + 1], z[k : k + 1])[0]:
                continue
            x, y = int(uv[k, 0]), int(uv[k, 1])
            ys, xs = slice(max(0, y - h), y + h + 1), slice(max(0, x - h), x + h + 1)
            rgb[ys, xs] = self.rgb[k]
            depth[ys, xs] = z[k]
        covered = np.isfinite(depth)
        return RenderResult(rgb.astype(np.float32), covered.astype(np.float32), np.where(covered, depth, 0).astype(np.float32))


def load_points(artifacts) -> PointSplatRenderer:
    with np.load(artifacts["points"].file("points.npz")) as z:
        xyz, rgb = z["xyz"], z["rgb"]
    return PointSplatRenderer(xyz, rgb, POINTS_STAGE.params_of(artifacts["points"]).point_size)


POINTS = Method(
    name="points",
    proxy=POINTS_STAGE,
    load=load_points,
    renderer_version="1",
    render_inputs=(),
    help="the SfM points as squares (a test method)",
)


@pytest.fixture
def points_method():
    registry.register(POINTS)
    yield POINTS
    registry.unregister(POINTS.name)


FAST = ("path.duration=1", "path.fps=6")


def test_a_method_declared_in_the_tests_runs_through_video_and_evaluate(points_method, small_run, tmp_path):
    import shutil

    photos, wd0, _ = small_run
    wd = tmp_path / "w"
    shutil.copytree(wd0, wd)
    cfg = build_config(None, FAST, {("run", "method"): "points"})
    records, arts = run_pipeline(photos, wd, cfg, with_eval=True, show_progress=False)
    computed = {r.stage for r in records if r.computed}
    assert computed == {"split", "points", "fit", "path", "video", "evaluate"}, "ingest and sfm come from the cache"
    assert arts["video"].meta["inputs"].keys() == {"points", "path", "ingest"}, "video reads what the renderer declares"
    assert (wd / "out" / "flythrough.mp4").stat().st_size > 1000
    metrics = json.loads((wd / "out" / "metrics.json").read_text())
    assert metrics["method"] == "points" and metrics["heldout"]["count"] == 2
    assert 5 < metrics["heldout"]["psnr"] < 40
    res = CliRunner().invoke(cli, ["methods"])
    assert "points" in res.output and "the SfM points as squares" in res.output
    res = CliRunner().invoke(cli, ["run", str(photos), "--workdir", str(wd), "--method", "points", "--set", "points.point_size=0"])
    assert res.exit_code == 2 and "points.point_size = 0.0: expected > 0" in res.output
    # a new renderer version re-renders without re-fitting the proxy
    registry.unregister("points")
    registry.register(Method(**{**POINTS.__dict__, "renderer_version": "2"}))
    records, _ = run_pipeline(photos, wd, cfg, with_eval=True, show_progress=False)
    assert {r.stage for r in records if r.computed} == {"fit", "video", "evaluate"}


def test_registering_a_taken_name_is_refused(points_method):
    with pytest.raises(ValueError, match="already registered"):
        registry.register(POINTS)
    impostor = Stage("sfm", "1", PointsParams, (), run_points, "another stage named sfm")
    with pytest.raises(ValueError, match="stage 'sfm'"):
        registry.register(Method(**{**POINTS.__dict__, "name": "other", "proxy": impostor}))
    # a method may share another's proxy stage with a renderer of its own
    shared = registry.register(Method(**{**POINTS.__dict__, "name": "points2"}))
    try:
        assert registry.stages()["points"] is POINTS_STAGE and "points2" in registry.methods()
    finally:
        registry.unregister(shared.name)


# -- the renderer contract, over every registered method ----------------------------------

# Parameters that keep each built-in method's proxy small; a method not listed runs with
# its defaults.
SMALL = {
    "mesh": ("mesh.max_faces=20000",),
    "gs": ("gaussians.iterations=60", "gaussians.densify_from=20", "gaussians.densify_until=50", "gaussians.densify_every=10"),
    "mpi": ("mpi.references=2", "mpi.iterations=30", "mpi.planes=16", "mpi.max_size=160"),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(registry.methods()) + ["points"])
def test_renderer_contract(name, small_depth_run, request):
    from pipeline.stages.sfm import read_sfm
    from pipeline.stages.split import read_split

    if name == "points":
        request.getfixturevalue("points_method")
    photos, wd = small_depth_run
    method = registry.get_method(name)
    cfg = build_config(None, SMALL_DEPTH + SMALL.get(name, ()), {("run", "method"): name})
    _, arts = run_pipeline(photos, wd, cfg, until=method.proxy.name, show_progress=False)
    _, split = run_pipeline(photos, wd, cfg, until="split", show_progress=False)
    arts = {**split, **arts}
    renderer = method.load_renderer(arts)
    sfm = read_sfm(arts["sfm"])
    held_out = sfm.camera(read_split(arts["split"]).test[0])
    for cam in (held_out, held_out.scaled(64, 48)):
        res = renderer.render(cam)
        H, W = cam.height, cam.width
        assert res.rgb.shape == (H, W, 3) and res.alpha.shape == (H, W) and res.depth.shape == (H, W)
        assert res.rgb.dtype == res.alpha.dtype == res.depth.dtype == np.float32
        assert np.isfinite(res.rgb).all() and res.rgb.min() >= 0 and res.rgb.max() <= 1
        assert res.alpha.min() >= 0 and res.alpha.max() <= 1
        covered = res.alpha > 0.5
        assert covered.mean() > 0.05, "a held-out view of the capture shows some of the proxy"
        assert np.isfinite(res.depth).all() and (res.depth[covered] > 0).all(), "depth where the proxy covers"
        assert res.to_uint8().dtype == np.uint8
