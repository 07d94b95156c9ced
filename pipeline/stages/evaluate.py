"""evaluate: score held-out and novel views the way the 3DGS papers do.

Held-out views (the split stage's `test`, never seen by the proxy) are rendered at their
own poses and compared with their undistorted photos; on the sample capture, the
separate novel views are rendered at their true poses, brought into the SfM frame by the
Sim3 that aligns the true training camera centres to the estimated ones. Scores:
pipeline.eval.metrics (PSNR, SSIM as the 3DGS evaluation code computes them). Output:
`metrics.json` {"method", "heldout": {"psnr", "ssim", "per_image": [...]}, "novel": ...}
and `eval/<kind>_<name>.png` (rendered | true, side by side).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np

from ..core.params import Params, param
from ..core.stage import RENDERER, Stage, StageContext, renderer_fingerprint
from ..eval.metrics import score
from ..eval.poses import load_gt_cameras, match_names
from ..geometry.camera import Camera
from ..geometry.transforms import umeyama
from ..io.images import read_rgb_float, working_scale
from .ingest import Manifest, read_manifest
from .sfm import read_sfm
from .split import read_split


@dataclass(frozen=True)
class EvaluateParams(Params):
    save_images: bool = param(True, "write rendered | true pairs to eval/")
    max_size: int = param(1600, "views are scored at most this many pixels on their longest side (the photo downscaled, the camera with it), as the 3DGS papers train and score at up to 1600 px", ge=64)


def _summary(rows: list[dict]) -> dict | None:
    if not rows:
        return None
    return {
        "psnr": float(np.mean([r["psnr"] for r in rows])),
        "ssim": float(np.mean([r["ssim"] for r in rows])),
        "count": len(rows),
        "per_image": rows,
    }


def truth_pairs(manifest: Manifest, estimated: list[Camera]) -> list[tuple[Camera, Camera]]:
    """(estimated, true) camera pairs of a capture with true cameras, the estimated ones
    named by their source photos as the truth is; empty without a truth."""
    if manifest.ground_truth_cameras is None:
        return []
    src_of = {e.name: e.source for e in manifest.photos}
    renamed = [Camera(c.K, c.R, c.t, c.width, c.height, src_of.get(c.name, c.name)) for c in estimated]
    return match_names(renamed, load_gt_cameras(manifest.ground_truth_cameras))


def novel_cameras(manifest: Manifest, estimated: list[Camera]) -> list[tuple[Camera, str]]:
    """Novel-view cameras moved into the SfM frame, with their image paths."""
    if not manifest.has_novel:
        return []
    pairs = truth_pairs(manifest, estimated)
    if len(pairs) < 3:
        return []
    sim = umeyama(np.array([t.center for _, t in pairs]), np.array([e.center for e, _ in pairs]))  # true -> SfM
    novel_truth = load_gt_cameras(manifest.novel_cameras)
    return [(sim.apply_to_camera(novel_truth[name]), str(img)) for name, img in manifest.novel_views()]


def run(ctx: StageContext) -> dict:
    sfm = read_sfm(ctx.inputs["sfm"])
    test = read_split(ctx.inputs["split"]).test
    renderer = ctx.renderer()
    jobs = [("heldout", sfm.camera(n), str(sfm.image_path(n))) for n in test]
    jobs += [("novel", cam, img) for cam, img in novel_cameras(read_manifest(ctx.inputs["ingest"]), sfm.cameras)]
    rows: dict[str, list] = {"heldout": [], "novel": []}
    if ctx.params.save_images:
        (ctx.out / "eval").mkdir()
    for kind, cam, img_path in ctx.progress.track(jobs, "rendering evaluation views"):
        truth = read_rgb_float(img_path)
        s = working_scale(truth.shape[1], truth.shape[0], 1.0, ctx.params.max_size)
        if s < 1:
            truth = cv2.resize(truth, (max(1, round(truth.shape[1] * s)), max(1, round(truth.shape[0] * s))), interpolation=cv2.INTER_AREA)
        if truth.shape[:2] != (cam.height, cam.width):
            cam = cam.scaled(truth.shape[1], truth.shape[0])
        result = renderer.render(cam)
        psnr, ssim = score(result.rgb, truth)
        rows[kind].append({"name": cam.name, "psnr": psnr, "ssim": ssim, "empty_share": float(np.mean(result.alpha < 0.5))})
        if ctx.params.save_images:
            pair = np.concatenate([result.to_uint8(), np.round(truth * 255).astype(np.uint8)], axis=1)
            cv2.imwrite(str(ctx.out / "eval" / f"{kind}_{cam.name.rsplit('.', 1)[0]}.png"), cv2.cvtColor(pair, cv2.COLOR_RGB2BGR))
    metrics = {"method": ctx.method.name, "heldout": _summary(rows["heldout"]), "novel": _summary(rows["novel"])}
    (ctx.out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return {k: (None if v is None else {"psnr": v["psnr"], "ssim": v["ssim"], "count": v["count"]}) for k, v in metrics.items() if k != "method"}


STAGE = Stage(
    name="evaluate",
    version="1",
    params=EvaluateParams,
    fingerprint=renderer_fingerprint,
    needs=(RENDERER, "sfm", "split", "ingest"),
    run=run,
    summary="PSNR / SSIM of held-out and novel views",
    exports=(("metrics.json", "metrics.json"), ("eval", "eval")),
)
