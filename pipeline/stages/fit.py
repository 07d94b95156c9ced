"""fit: how well the proxy explains each training view, and which views it explains far
worse than the rest (their poses are suspect).

Every training view is rendered with the method's renderer (at most `max_size` pixels
long) and scored against its photo. Renderers that blend photos (planar, mesh, ldi) would
return the view's own photo, so they render it from the other photos where they can
(`render_without(camera, name)`): a leave-one-out check. A view scoring more than
`outlier_db` below the median (and more than 3 robust standard deviations) is named in a
warning and in `fit.json` {"views": [{"name", "psnr", "ssim", "left_out"}], "median_psnr",
"suspect": [names]}.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ..core.params import Params, param
from ..core.stage import RENDERER, Stage, StageContext, renderer_fingerprint
from ..eval.metrics import score
from .sfm import read_sfm
from .split import read_split


@dataclass(frozen=True)
class FitParams(Params):
    max_size: int = param(480, "training views are rendered at most this many pixels long for the check", ge=32)
    outlier_db: float = param(10.0, "a view whose PSNR is this many dB below the median is named as suspect", gt=0)


def suspects(psnrs: dict[str, float], outlier_db: float) -> list[str]:
    """Names whose PSNR is below the median by more than outlier_db and by more than 3
    robust standard deviations (1.4826 x the median absolute deviation)."""
    if len(psnrs) < 4:
        return []
    values = np.array(list(psnrs.values()))
    median = float(np.median(values))
    spread = 1.4826 * float(np.median(np.abs(values - median)))
    margin = max(outlier_db, 3.0 * spread)
    return sorted(n for n, v in psnrs.items() if v < median - margin)


def run(ctx: StageContext) -> dict:
    p: FitParams = ctx.params
    sfm = read_sfm(ctx.inputs["sfm"])
    renderer = ctx.renderer()
    without = getattr(renderer, "render_without", None)
    rows = []
    train = read_split(ctx.inputs["split"]).train
    task = ctx.progress.task("rendering the training views", len(train))
    for cam, photo in sfm.iter_views(train, max_size=p.max_size):
        task.advance()
        result = without(cam, cam.name) if without else renderer.render(cam)
        psnr, ssim = score(result.rgb, photo)
        rows.append({"name": cam.name, "psnr": psnr, "ssim": ssim, "left_out": without is not None})
    psnrs = {r["name"]: r["psnr"] for r in rows}
    bad = suspects(psnrs, p.outlier_db)
    median = float(np.median(list(psnrs.values()))) if psnrs else None
    if bad:
        worst = ", ".join(f"{n} ({psnrs[n]:.1f} dB)" for n in bad[:8])
        ctx.warn(
            f"{len(bad)} training view(s) fit far worse than the median of {median:.1f} dB: {worst}"
            + (" ..." if len(bad) > 8 else "") + "; their poses are suspect (a look-alike side of the scene?)"
        )
    (ctx.out / "fit.json").write_text(json.dumps({"views": rows, "median_psnr": median, "suspect": bad}, indent=1))
    return {"median_psnr": median, "suspect": bad}


STAGE = Stage(
    name="fit",
    version="1",
    params=FitParams,
    fingerprint=renderer_fingerprint,
    needs=(RENDERER, "sfm", "split"),
    run=run,
    summary="score every training view against the proxy (leave-one-out where the renderer blends photos); name the outliers",
)
