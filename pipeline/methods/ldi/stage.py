"""ldi: layered depth images (Shade et al. 1998) built from the filtered depth maps.

The reference cameras are the training views, at most MAX_REFERENCES of them; of a larger
capture, by default those that best cover the fly-through's frames (references.py), or
spread over the capture. The depth maps of each reference's `source_views` nearest
training views (the depths that `min_consistent` neighbouring views confirm and no more
than `max_seen_through` see through) are unprojected with their colours and projected
into the reference; per reference pixel the samples are sorted by depth and merged into
layers: a sample within `depth_tolerance` (relative) of the current layer's front joins it
(colour and depth averaged, weighted by the cosine between the sample's and the
reference's viewing rays), a farther one starts the next layer. A pixel keeps its
`layers` front-most layers with at least `min_support` samples. `layers = 1` keeps only
the front surface: plain depth-image warping (Chen & Williams 1993) with every view's
colour merged in.

Free space (after Merrell et al. 2007, "Real-time visibility-based fusion of depth maps"):
a layer is then left out where more source views see through it than `free_space` times
its support, each such view's depth map (every depth the depth stage kept) showing a
surface beyond the layer's point. A wrong depth floats in space that the views around it
see empty, and over many source views those few wrong depths pass `min_support`; a
surface behind the front is hidden from the views that do not see it, not seen through.

Filtered depth maps leave textureless surfaces empty (on a tiled floor most of the image),
and an LDI built from them alone renders those parts as background. With `fill_uncovered`
a reference pixel that no depth sample reaches gets one front sample: the reference
photo's own colour at a depth filled from the covered pixels around it (a thin plate in
inverse depth, depth_fill.py: exact on a plane, never beyond the nearest and farthest
surfaces seen), marked by support 0 (inferred, not observed). With
`fill_from_unconfirmed` the reference's own depths that passed the depth stage but too
few views confirm to be samples (`min_consistent`) give the fill its depth where they
form islands of at least MIN_ANCHOR_SHARE of the image (layer_arrays.py): on a surface
only a few views see well (a capture's edge, a wide baseline) they beat an interpolation
from elsewhere, and speckles of them are too often wrong.

With `front_from_photo` each pixel's front layer takes its colour from the reference's
own photo rather than the mean of the samples merged into it: along each reference ray
the photo shows exactly the front surface, sharp, where the mean blurs the views' small
misregistrations together. The layers behind keep the mean (the photo does not see them).

Output per reference r: `ldi_<r>.npz` with offsets (H*W + 1,) int64 (pixel p's layers are
entries offsets[p]:offsets[p+1], front to back), depth (M,) float32 z in scene units,
color (M, 3) uint8, support (M,) float32 (summed weights); `ldi.json`: the reference
cameras, sizes and layer statistics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ...core.cache import Artifact
from ...core.errors import InputError
from ...core.params import Params, param
from ...core.stage import Stage, StageContext
from ...geometry.camera import Camera
from ...io.images import read_rgb, rgb_float
from ...render import BACKGROUND_HELP, BackgroundChoice, view_costs
from ...stages.depth import read_depth
from ...stages.path import load_path
from ...stages.sfm import read_sfm
from ...stages.split import read_split
from .layer_arrays import complete_front_layer, front_colour_from_photo, front_samples, without_seen_through
from .references import choose_references


# With references = 0 every training view is a reference, up to MAX_REFERENCES: the
# renderer draws each frame from its two nearest references, whose samples stretch and
# whose disocclusions widen the farther they are, so each added reference helps the views
# near it (BENCHMARKS.md, "The LDI's references"), at the cost of the stage's time (each
# reference gathers its source views' samples) and the renderer's memory (it holds them all).
MAX_REFERENCES = 64
# Each reference's samples come from at most its MAX_SOURCE_VIEWS nearest training views:
# with the free-space test every view gathered adds samples where the reference has none,
# but costs the stage time and memory, and the far views add least (BENCHMARKS.md, "The
# LDI at scale").
MAX_SOURCE_VIEWS = 64


@dataclass(frozen=True)
class LdiParams(Params):
    references: int = param(
        0, f"reference LDIs; 0: every training view, at most {MAX_REFERENCES}", ge=0
    )
    choose_references: Literal["path", "spread"] = param(
        "path", "path: the training views that best cover the fly-through's frames (their depth samples seen from the path); spread: spread over the capture"
    )
    source_views: int = param(
        MAX_SOURCE_VIEWS,
        "training views each reference gathers depth samples from, its nearest by view cost; 0: all (the stage's time and memory grow with them)",
        ge=0,
    )
    layers: int = param(4, "layers kept per pixel; 1 = plain depth-image warping", ge=1)
    depth_tolerance: float = param(0.02, "relative depth gap that separates two surfaces", gt=0, lt=1)
    min_support: float = param(0.5, "cosine-weighted samples a layer needs to be kept", ge=0)
    free_space: float = param(2.0, "a layer is left out where more of its reference's source views see through it (their depth maps show a surface beyond it) than this times its support; 0: no layer is", ge=0)
    min_consistent: int = param(4, "depths fewer neighbouring views confirm are left out (every kept sample is warped into the new views, so a wrong one is a visible floater; the depth stage keeps what depth.min_consistent views confirm)", ge=1)
    max_seen_through: int = param(0, "depths that more neighbouring views see through (each sees a surface beyond the point: it floats in space they see empty) are left out", ge=0)
    fill_uncovered: bool = param(True, "reference pixels no depth sample reaches get the reference photo's colour at an interpolated depth")
    fill_from_unconfirmed: bool = param(True, "the fill takes the reference's own depths that fewer than min_consistent views confirm where it has them, and interpolates only where it has none")
    front_from_photo: bool = param(True, "each pixel's front layer takes the reference photo's colour (sharp) instead of the mean of the views' samples")
    background: BackgroundChoice = param("auto", BACKGROUND_HELP)


def reference_count(p: LdiParams, training_views: int) -> int:
    """How many reference LDIs to build for a capture of `training_views`."""
    if p.references:
        return p.references
    return min(training_views, MAX_REFERENCES)


def source_views(cams: list[Camera], r: int, k: int, radius: float) -> list[int]:
    """Indices, ascending, of the k training views cams nearest cams[r] by view cost
    (pipeline.render.view_costs; r itself among them); all of them where k is 0 or >= len(cams)."""
    if k == 0 or k >= len(cams):
        return list(range(len(cams)))
    costs = view_costs(cams, cams[r], radius)
    costs[r] = -1.0  # the reference's own view first, whatever rounding gives its cost
    return sorted(int(i) for i in np.argsort(costs, kind="stable")[:k])


def build_ldi(ref: Camera, views: list[tuple[Camera, np.ndarray, np.ndarray]], p: LdiParams):
    """One LDI for `ref` from views = [(camera, depth (H, W), photo (H, W, 3) uint8)]."""
    # numba: imported when an LDI is built, not with the registry
    from .layers import merge_layers
    from .samples import order_by_pixel_and_depth, samples_in_reference

    pix_all, z_all, c_all, w_all = [], [], [], []
    for cam, depth, rgb in views:
        if rgb.dtype != np.uint8:
            raise TypeError(f"build_ldi: photos are uint8 as decoded, not {rgb.dtype}")
        pix, z, color, weight = samples_in_reference(
            depth, rgb, np.linalg.inv(cam.K), cam.R, cam.t, ref.R, ref.t, ref.K, ref.width, ref.height
        )
        inside = pix >= 0
        if inside.any():
            pix_all.append(pix[inside])
            z_all.append(z[inside])
            c_all.append(color[inside])
            w_all.append(weight[inside])
    if not pix_all:
        return None
    # one array at a time, each view's parts let go as it is joined: a reference of a large
    # capture gathers tens of millions of samples (36 bytes each)
    pix, z, color, weight = (_joined(parts) for parts in (pix_all, z_all, c_all, w_all))
    order = order_by_pixel_and_depth(pix, z, ref.width * ref.height)
    return merge_layers(pix, z, color, weight, order, ref.width * ref.height, p.depth_tolerance, p.layers, p.min_support)


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    """np.concatenate(parts), emptying the list."""
    out = np.concatenate(parts)
    parts.clear()
    return out


def run(ctx: StageContext) -> dict:
    p: LdiParams = ctx.params
    dmaps = read_depth(ctx.inputs["depth"])
    train = set(read_split(ctx.inputs["split"]).train)
    names = sorted(n for n in dmaps.depths if n in train)
    if not names:
        raise InputError("ldi: the depth stage produced no depth maps for the training views")
    # photos at the depth maps' resolution, as decoded (uint8: every view's is held)
    views = [(dmaps.cameras[n], dmaps.confirmed(n, p.min_consistent, p.max_seen_through), read_rgb(dmaps.image_path(n))) for n in names]
    cams = [v[0] for v in views]
    path = load_path(ctx.inputs["path"])[0] if p.choose_references == "path" else None
    task = ctx.progress.task("choosing the references that cover the path" if path else "choosing the references", None)
    refs = choose_references(cams, [v[1] for v in views], reference_count(p, len(cams)), p.choose_references, path)
    task.done()
    radius = read_sfm(ctx.inputs["sfm"]).radius
    info = {"references": []}
    for r in ctx.progress.track(refs, "building layered depth images"):
        ref = cams[r]
        sources = source_views(cams, r, p.source_views, radius)
        res = build_ldi(ref, [views[i] for i in sources], p)
        if res is None:
            ctx.warn(f"reference {ref.name}: no depth sample projects into it; skipped")
            continue
        if p.free_space > 0:
            # every depth the depth stage kept, confirmed or not: each is its own view's evidence
            # of the free space in front of it
            witnesses = [(cams[i], dmaps.depths[names[i]]) for i in sources]
            res = without_seen_through(ref, res, witnesses, p.free_space, p.depth_tolerance)
        photo = rgb_float(views[r][2])
        if p.fill_uncovered:
            weak = dmaps.confirmed(names[r], 1, p.max_seen_through) if p.fill_from_unconfirmed else None
            res = complete_front_layer(res, photo, weak)
        offsets, depth, color, support = res
        if p.front_from_photo:
            color = front_colour_from_photo(offsets, color, photo)
        covered, front = front_samples(offsets)
        observed = float(np.sum(support[front] > 0)) / len(covered)
        np.savez_compressed(
            ctx.out / f"ldi_{len(info['references'])}.npz",
            offsets=offsets, depth=depth.astype(np.float32),
            color=np.clip(np.round(color * 255), 0, 255).astype(np.uint8), support=support.astype(np.float32),
        )
        info["references"].append({
            "name": ref.name, "camera": ref.to_json(), "samples": int(len(depth)),
            "covered": observed, "filled": float(np.mean(covered)) - observed, "layered": float(np.mean(np.diff(offsets) > 1)),
            "bytes": int(offsets.nbytes + len(depth) * (4 + 3 + 4)),
        })
    if not info["references"]:
        raise InputError("ldi: no reference LDI could be built (the depth maps project into none of them)")
    (ctx.out / "ldi.json").write_text(json.dumps(info, indent=1))
    cov = np.mean([r["covered"] for r in info["references"]])
    lay = np.mean([r["layered"] for r in info["references"]])
    fill = np.mean([r["filled"] for r in info["references"]])
    ctx.info(
        f"{len(info['references'])} reference LDIs ({'every view' if len(refs) == len(cams) else 'covering the path' if path else 'spread over the capture'}) for "
        f"{len(cams)} training views: {cov:.0%} of pixels covered by depth samples"
        + (f", {fill:.0%} filled" if p.fill_uncovered else "") + f", {lay:.0%} with more than one layer"
    )
    return {"references": len(info["references"]), "covered": cov, "layered": lay}


STAGE = Stage(
    name="ldi",
    version="15",
    params=LdiParams,
    needs=("depth", "sfm", "split", "path"),
    run=run,
    summary="layered depth images in reference cameras from the filtered depth maps",
    # the fly-through only where the references are chosen to cover it: a spread choice
    # keeps its LDIs when the path changes
    needs_for=lambda p: ("depth", "sfm", "split") + (("path",) if p.choose_references == "path" else ()),
)


@dataclass(frozen=True)
class ReferenceLdi:
    """One reference LDI as stored: its camera and flat layer arrays (see the module
    docstring: offsets (H*W + 1,), depth (M,), color (M, 3) uint8, support (M,))."""

    camera: Camera
    offsets: np.ndarray
    depth: np.ndarray
    color: np.ndarray
    support: np.ndarray


def read_ldis(artifact: Artifact) -> tuple[LdiParams, list[ReferenceLdi]]:
    """The parameters an ldi artifact was built with and its reference LDIs."""
    info = json.loads(artifact.file("ldi.json").read_text())
    refs = []
    for i, ref in enumerate(info["references"]):
        with np.load(artifact.file(f"ldi_{i}.npz")) as z:
            refs.append(ReferenceLdi(Camera.from_json(ref["camera"]), z["offsets"], z["depth"], z["color"], z["support"]))
    return STAGE.params_of(artifact), refs
