"""evaluate: score held-out and novel views the way the 3DGS papers do.

Held-out views (the split stage's `test`, never seen by the proxy) are rendered at their
own poses and compared with their undistorted photos; on the sample capture, the
separate novel views are rendered at their true poses, brought into the SfM frame by the
Sim3 that aligns the true training camera centres to the estimated ones.

PSNR and SSIM come from scikit-image, SSIM with the 11x11 Gaussian window of sigma 1.5
of Wang et al. (as the 3DGS evaluation code uses), on RGB in [0, 1]. Output:
`metrics.json` {"method", "heldout": {"psnr", "ssim", "per_image": [...]}, "novel": ...}
and `eval/<name>.png` (rendered | true, side by side).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import cv2
import numpy as np

from ..imaging import read_rgb_float
from ..camera import Camera, cameras_from_reconstruction
from ..colmap_io import read_model
from ..dag import Stage, StageContext
from ..eval_poses import load_gt_cameras, match_names
from ..geometry import umeyama
from ..render import load_proxy, render, renderer_fingerprint
from .ingest import read_manifest
from .split import read_split


@dataclass(frozen=True)
class EvaluateParams:
    """save_images: write rendered|true pairs to eval/."""

    save_images: bool = True


def score(rendered: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """PSNR (dB) and SSIM of two (H, W, 3) float images in [0, 1]."""
    from skimage.metrics import peak_signal_noise_ratio, structural_similarity

    psnr = peak_signal_noise_ratio(truth, rendered, data_range=1.0)
    ssim = structural_similarity(
        truth, rendered, channel_axis=2, data_range=1.0, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )
    return float(psnr), float(ssim)


def _summary(rows: list[dict]) -> dict | None:
    if not rows:
        return None
    return {
        "psnr": float(np.mean([r["psnr"] for r in rows])),
        "ssim": float(np.mean([r["ssim"] for r in rows])),
        "count": len(rows),
        "per_image": rows,
    }


def novel_cameras(ingest_art, manifest: dict, estimated: list[Camera]) -> list[tuple[Camera, str]]:
    """Novel-view cameras moved into the SfM frame, with their image paths."""
    if "novel" not in manifest or "ground_truth_cameras" not in manifest:
        return []
    truth = load_gt_cameras(ingest_art.file(manifest["ground_truth_cameras"]))
    src_of = {e["name"]: e["source"] for e in manifest["images"]}
    renamed = [Camera(c.K, c.R, c.t, c.width, c.height, src_of.get(c.name, c.name)) for c in estimated]
    pairs = match_names(renamed, truth)
    if len(pairs) < 3:
        return []
    sim = umeyama(np.array([t.center for _, t in pairs]), np.array([e.center for e, _ in pairs]))  # true -> SfM
    out = []
    for name, cam in load_gt_cameras(ingest_art.file("novel/ground_truth_cameras.json")).items():
        R = cam.R @ sim.R.T
        center = sim.apply(cam.center[None])[0]
        img = ingest_art.file(f"novel/images/{name.rsplit('.', 1)[0]}.png")
        out.append((Camera(cam.K, R, -R @ center, cam.width, cam.height, name), str(img)))
    return out


def run(ctx: StageContext) -> dict:
    sfm, ingest = ctx.inputs["sfm"], ctx.inputs["ingest"]
    test = read_split(ctx.inputs["split"])["test"]
    cams = cameras_from_reconstruction(read_model(sfm.file("sparse/0")))
    by_name = {c.name: c for c in cams}
    proxy = load_proxy(ctx.proxy, ctx.inputs)
    jobs = [("heldout", by_name[n], str(sfm.file("images/" + n))) for n in test]
    jobs += [("novel", cam, img) for cam, img in novel_cameras(ingest, read_manifest(ingest), cams)]
    rows: dict[str, list] = {"heldout": [], "novel": []}
    if ctx.params.save_images:
        (ctx.out / "eval").mkdir()
    for kind, cam, img_path in ctx.progress.track(jobs, "rendering evaluation views"):
        truth = read_rgb_float(img_path)
        if truth.shape[:2] != (cam.height, cam.width):
            cam = cam.scaled(truth.shape[1], truth.shape[0])
        result = render(proxy, cam)
        psnr, ssim = score(result.rgb, truth)
        rows[kind].append({"name": cam.name, "psnr": psnr, "ssim": ssim, "empty_share": float(np.mean(result.alpha < 0.5))})
        if ctx.params.save_images:
            pair = np.concatenate([result.to_uint8(), np.round(truth * 255).astype(np.uint8)], axis=1)
            cv2.imwrite(str(ctx.out / "eval" / f"{kind}_{cam.name.rsplit('.', 1)[0]}.png"), cv2.cvtColor(pair, cv2.COLOR_RGB2BGR))
    metrics = {"method": ctx.method, "heldout": _summary(rows["heldout"]), "novel": _summary(rows["novel"])}
    (ctx.out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return {k: (None if v is None else {"psnr": v["psnr"], "ssim": v["ssim"], "count": v["count"]}) for k, v in metrics.items() if k != "method"}


STAGE = Stage(
    name="evaluate",
    version="1",
    params=EvaluateParams,
    fingerprint=renderer_fingerprint,
    needs=("proxy", "sfm", "split", "ingest"),
    run=run,
    summary="PSNR/SSIM of held-out and novel views",
    exports=(("metrics.json", "metrics.json"), ("eval", "eval")),
)
