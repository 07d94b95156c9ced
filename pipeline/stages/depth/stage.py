"""depth: per-view depth maps by multi-view stereo, in COLMAP's dense workspace layout.

Backends: ``cpu`` (mvs.py: an OpenCV plane sweep + geometric consistency), ``colmap``
(pycolmap.patch_match_stereo, which needs CUDA), ``auto`` (colmap where pycolmap has CUDA).
Only training views (the split stage) are reconstructed and used as sources.

Output (a COLMAP dense workspace, so pycolmap.stereo_fusion and COLMAP's tools read it)::

    images/<name>                         training images at the depth resolution
    sparse/                               the model with cameras rescaled to it
    stereo/depth_maps/<name>.geometric.bin    filtered z-depth (0 = none), W&H&C& header
    stereo/depth_maps/<name>.photometric.bin  before the consistency filter
    stereo/normal_maps/<name>.geometric.bin   camera-frame normals
    stereo/confidence/<stem>.npy          (H, W) uint8 count of consistent views (cpu backend)
    stereo/seen_through/<stem>.npy        (H, W) uint8 count of views that see past the depth (cpu)
    preview/<stem>.png                    coloured depth for people
    fused.ply                             pycolmap.stereo_fusion of the geometric maps
    depth.json                            per view: sources, depth range, kept share
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from ...core.cache import Artifact
from ...core.params import ParamError, Params, param
from ...core.stage import Stage, StageContext
from ...geometry.camera import Camera, cameras_from_reconstruction, depth_percentiles
from ...io.colmap import read_model
from ...io.colmap_dense import read_colmap_array, write_colmap_array
from ...io.glog import info_dropped
from ...io.images import read_rgb_float
from ..sfm import read_sfm
from ..split import read_split
from .sources import select_sources

@dataclass(frozen=True)
class DepthParams(Params):
    backend: Literal["auto", "cpu", "colmap"] = param("auto", "cpu: plane sweep on the CPU; colmap: COLMAP patch match (needs CUDA); auto: colmap where pycolmap has CUDA")
    scale: float = param(1.0, "depth resolution as a fraction of the undistorted photos", gt=0, le=1)
    max_size: int = param(800, "and at most this many pixels on the longest side (0 = no limit)", ge=0)
    num_depths: int = param(160, "plane-sweep hypotheses, uniform in inverse depth", ge=8)
    levels: int = param(1, "coarse-to-fine levels: each coarser level sweeps half the depths at half the resolution, each finer one searches only around its answer (0 = one sweep of every depth at full resolution)", ge=0, le=4)
    refine_radius: int = param(3, "at a finer level, hypotheses searched either side of each starting depth (the coarser answer, the good matches nearby)", ge=1)
    window: int = param(7, "NCC window side in pixels (odd)", ge=3)
    edges: bool = param(True, "cpu backend: re-decide the pixels whose window holds a depth edge with a window weighted by colour likeness to its centre (no foreground widened onto the background beside it)")
    num_sources: int = param(5, "source views per reference view", ge=1)
    scored_sources: int = param(2, "a pixel's matching cost is the mean of its this many best sources' (cpu backend; a source that does not see the point is left out), and each view's sources are chosen so that every SfM point is seen by this many", ge=1)
    min_triangulation_deg: float = param(2.0, "sources that see the shared SfM points at a smaller median angle are not used", ge=0)
    min_ncc: float = param(0.3, "photometric filter: lowest matching NCC kept", ge=-1, le=1)
    min_texture_std: float = param(0.004, "photometric filter: windows with less intensity spread (0..1) get no depth", ge=0)
    max_reproj_px: float = param(1.5, "geometric consistency: largest reprojection error in pixels", gt=0)
    max_rel_depth: float = param(0.01, "geometric consistency: largest relative depth difference", gt=0)
    consistency_views: int = param(10, "consistency is checked against this many nearest views with a depth map", ge=1)
    min_consistent: int = param(2, "views that must agree for a depth to be kept", ge=1)
    fuse: bool = param(True, "run pycolmap.stereo_fusion of the filtered maps into fused.ply")

    def check(self) -> None:
        if self.window % 2 == 0:
            raise ParamError("window", self.window, "expected an odd number >= 3")


def depth_range(cam: Camera, pts: np.ndarray) -> tuple[float, float] | None:
    """The plane sweep's depth range: the SfM points' 1st and 99th percentile depths,
    widened by a fifth and a quarter."""
    bounds = depth_percentiles(cam, pts)
    return None if bounds is None else (bounds[0] * 0.8, bounds[1] * 1.25)


def colorize(depth: np.ndarray) -> np.ndarray:
    """(H, W) depth -> (H, W, 3) BGR turbo colours in inverse depth, black where none."""
    valid = depth > 0
    out = np.zeros((*depth.shape, 3), np.uint8)
    if valid.any():
        inv = np.where(valid, 1.0 / np.maximum(depth, 1e-9), 0)
        lo, hi = np.percentile(inv[valid], [1, 99])
        norm = np.clip((inv - lo) / max(hi - lo, 1e-12), 0, 1)
        out = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        out[~valid] = 0
    return out


def _gray(path) -> np.ndarray:
    return cv2.cvtColor(cv2.imread(str(path), cv2.IMREAD_COLOR), cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0


def _write_workspace(ctx: StageContext, rec, names: list[str], p: DepthParams) -> dict[str, Camera]:
    """images/ at the depth resolution and sparse/ with cameras rescaled to it."""
    import pycolmap

    sfm = read_sfm(ctx.inputs["sfm"])
    (ctx.out / "images").mkdir()
    (ctx.out / "sparse").mkdir()
    small = pycolmap.Reconstruction(rec)
    done = set()
    for image in small.images.values():
        if image.camera_id in done:
            continue
        cam = small.cameras[image.camera_id]
        s = p.scale
        if p.max_size > 0:
            s = min(s, p.max_size / max(cam.width, cam.height))
        if s < 1:
            cam.rescale(max(8, round(cam.width * s)), max(8, round(cam.height * s)))
            small.cameras[image.camera_id] = cam
        done.add(image.camera_id)
    cams = {c.name: c for c in cameras_from_reconstruction(small)}
    for n in names:
        img = cv2.imread(str(sfm.image_path(n)), cv2.IMREAD_COLOR)
        c = cams[n]
        if img.shape[1] != c.width or img.shape[0] != c.height:
            img = cv2.resize(img, (c.width, c.height), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(ctx.out / "images" / n), img)
    small.write_binary(str(ctx.out / "sparse"))
    return cams


def _colmap_depth(ctx: StageContext, names: list[str], sources: dict[str, list[str]], p: DepthParams):
    """COLMAP's patch match stereo (CUDA) into stereo/. Returns photometric and filtered
    depth maps and the per-pixel consistent-view counts (1 where kept); COLMAP counts no
    views that see through a depth (None)."""
    import pycolmap

    stereo = ctx.out / "stereo"
    with open(stereo / "patch-match.cfg", "w") as f:
        for n in names:
            f.write(f"{n}\n{', '.join(sources[n]) if sources[n] else '__auto__, 20'}\n")
    with open(stereo / "fusion.cfg", "w") as f:
        f.write("".join(f"{n}\n" for n in names))
    opts = pycolmap.PatchMatchOptions()
    opts.window_radius = p.window // 2
    opts.filter_min_num_consistent = p.min_consistent
    task = ctx.progress.task("COLMAP patch match (CUDA)", None)
    with info_dropped():
        pycolmap.patch_match_stereo(str(ctx.out), options=opts)
    task.done()
    maps = stereo / "depth_maps"
    photometric = {n: read_colmap_array(maps / f"{n}.photometric.bin") for n in names if (maps / f"{n}.photometric.bin").exists()}
    filtered = {n: read_colmap_array(maps / f"{n}.geometric.bin") for n in names if (maps / f"{n}.geometric.bin").exists()}
    return photometric, filtered, {n: (filtered[n] > 0).astype(np.uint8) for n in filtered}, None


def _cpu_depth(ctx, names, sources, cams, full, points, visibility, info, p: DepthParams):
    """The plane sweep of every view with sources, then the geometric-consistency
    filter against the nearest views with a depth map. Returns photometric and filtered
    depth maps, the consistent-view and seen-through counts; records each view's depth
    range in `info`."""
    from .mvs import SweepOptions, consistency_neighbours, geometric_filter, plane_sweep

    opt = SweepOptions(num_depths=p.num_depths, window=p.window, min_ncc=p.min_ncc, min_texture_std=p.min_texture_std,
                       levels=p.levels, refine_radius=p.refine_radius, edges=p.edges, scored_sources=p.scored_sources)
    needed = set(names).union(*(sources[n] for n in names))
    grays = {n: _gray(ctx.out / "images" / n) for n in sorted(needed)}
    photometric = {}
    per_view = {n: opt.hypotheses(cams[n].height, cams[n].width) for n in names}
    task = ctx.progress.task("plane sweep", sum(per_view.values()))
    for n in names:
        rng = depth_range(full[n], points[visibility.get(n, np.zeros(0, int))])
        if rng is None:
            ctx.warn(f"{n}: too few SfM points to bound the depth range; no depth map")
            info[n] = {"sources": sources[n], "skipped": True}
            task.advance(per_view[n])
            continue
        guide = read_rgb_float(ctx.out / "images" / n) if p.edges else None
        d, _ = plane_sweep(cams[n], grays[n], [(cams[s], grays[s]) for s in sources[n]], rng, opt, progress=task.advance, guide=guide)
        photometric[n] = d
        info[n] = {"sources": sources[n], "depth_range": list(rng)}
    task.done()
    neighbours = consistency_neighbours({n: full[n] for n in photometric}, p.consistency_views)
    return (photometric, *geometric_filter(cams, photometric, neighbours, p.max_reproj_px, p.max_rel_depth, p.min_consistent))


def _write_maps(ctx: StageContext, cams, photometric, filtered, counts, seen_through, info) -> float:
    """The depth, normal and confidence maps and previews in COLMAP's layout; returns
    the share of pixels that kept a depth."""
    from .mvs import normals_from_depth

    stereo = ctx.out / "stereo"
    (ctx.out / "preview").mkdir()
    kept_total, pix_total = 0, 0
    for n, d in filtered.items():
        stem = os.path.splitext(n)[0]
        write_colmap_array(stereo / "depth_maps" / f"{n}.geometric.bin", d)
        if n in photometric:
            write_colmap_array(stereo / "depth_maps" / f"{n}.photometric.bin", photometric[n])
        write_colmap_array(stereo / "normal_maps" / f"{n}.geometric.bin", normals_from_depth(cams[n], d))
        np.save(stereo / "confidence" / f"{stem}.npy", counts[n])
        if seen_through is not None:
            np.save(stereo / "seen_through" / f"{stem}.npy", seen_through[n])
        cv2.imwrite(str(ctx.out / "preview" / f"{stem}.png"), colorize(d))
        info.setdefault(n, {})["kept_share"] = float(np.mean(d > 0))
        kept_total += int(np.count_nonzero(d > 0))
        pix_total += d.size
    with open(stereo / "fusion.cfg", "w") as f:
        f.write("".join(f"{n}\n" for n in filtered))
    return kept_total / max(pix_total, 1)


def _fuse(ctx: StageContext, p: DepthParams) -> int:
    """pycolmap.stereo_fusion of the geometric maps into fused.ply; returns its points."""
    import pycolmap

    task = ctx.progress.task("stereo fusion", None)
    fopts = pycolmap.StereoFusionOptions()
    fopts.min_num_pixels = max(2, min(5, p.min_consistent + 1))
    with info_dropped():  # it logs its options and progress at INFO
        fused = pycolmap.stereo_fusion(str(ctx.out / "fused.ply"), str(ctx.out), input_type="geometric", options=fopts, output_type="PLY")
    task.done()
    return int(fused.num_points3D()) if hasattr(fused, "num_points3D") else 0


def run(ctx: StageContext) -> dict:
    import pycolmap

    p: DepthParams = ctx.params
    sfm = read_sfm(ctx.inputs["sfm"])
    rec, full = sfm.reconstruction, sfm.cameras_by_name
    names = [n for n in read_split(ctx.inputs["split"]).train if n in full]
    cams = _write_workspace(ctx, rec, names, p)
    xyz, _, _ = sfm.points
    sources = select_sources(xyz, sfm.visibility, names, full, p.num_sources, p.min_triangulation_deg, p.scored_sources)
    backend = p.backend if p.backend != "auto" else ("colmap" if pycolmap.has_cuda else "cpu")
    for sub in ("depth_maps", "normal_maps", "confidence", "seen_through"):
        (ctx.out / "stereo" / sub).mkdir(parents=True, exist_ok=True)
    info: dict[str, dict] = {}
    for n in names:
        if not sources[n]:
            ctx.warn(f"{n}: no usable source views (too few shared points or too small a baseline); no depth map")
            info[n] = {"sources": [], "skipped": True}
    with_sources = [n for n in names if sources[n]]
    if backend == "colmap":
        photometric, filtered, counts, seen_through = _colmap_depth(ctx, with_sources, sources, p)
    else:
        photometric, filtered, counts, seen_through = _cpu_depth(ctx, with_sources, sources, cams, full, xyz, sfm.visibility, info, p)
    share = _write_maps(ctx, cams, photometric, filtered, counts, seen_through, info)
    fused_points = _fuse(ctx, p) if p.fuse and filtered else 0
    (ctx.out / "depth.json").write_text(json.dumps({"backend": backend, "views": info, "kept_share": share, "fused_points": fused_points}, indent=1))
    ctx.info(f"{len(filtered)} depth maps ({backend}), {share:.0%} of pixels kept, {fused_points} fused points")
    return {"backend": backend, "views": len(filtered), "kept_share": share, "fused_points": fused_points}


@dataclass(frozen=True)
class DepthMaps:
    """The typed contents of a depth artifact: cameras at the depth maps' resolution and
    the filtered (H, W) float32 z-depth maps (0 = no depth), for the views that have one."""

    artifact: Artifact
    cameras: dict[str, Camera]
    depths: dict[str, np.ndarray]
    consistent: dict[str, np.ndarray] | None
    """per view, (H, W) uint8 how many neighbouring views confirm each depth; None where
    the backend does not count them (COLMAP's maps are only kept or not)"""
    seen_through: dict[str, np.ndarray] | None = None
    """per view, (H, W) uint8 how many neighbouring views see farther than each depth along
    their ray to it (it floats in space they see as empty); None where not counted"""
    views: int | None = None
    """how many views of the artifact have a depth map, `depths` holding only some of them
    where read_depth was given names; None: those in `depths`"""

    def image_path(self, name: str) -> Path:
        """The view's photo at the depth maps' resolution."""
        return self.artifact.file("images/" + name)

    def confirmed(self, name: str, views: int, max_seen_through: int | None = None) -> np.ndarray:
        """The view's depth map with only the depths at least `views` other views confirm,
        or all the others where there are fewer (as the depth stage's own filter does), and,
        with `max_seen_through`, that no more views than that see through; all of its
        depths where the backend does not count them."""
        from .mvs import views_required

        d = self.depths[name]
        if self.consistent is None:
            return d
        others = (len(self.depths) if self.views is None else self.views) - 1
        keep = self.consistent[name] >= views_required(views, others)
        if max_seen_through is not None and self.seen_through is not None:
            keep &= self.seen_through[name] <= max_seen_through
        return np.where(keep, d, 0.0).astype(np.float32)


def read_depth(artifact: Artifact, names=None) -> DepthMaps:
    """The depth maps of a depth artifact: every view's, or only those of the views in
    `names` (an iterable of image names) that have one."""
    cams = {c.name: c for c in cameras_from_reconstruction(read_model(artifact.file("sparse")))}

    def map_file(n: str) -> Path:
        return artifact.file(f"stereo/depth_maps/{n}.geometric.bin")

    have = [n for n in cams if map_file(n).exists()]
    wanted = set(have if names is None else names)
    depths = {n: read_colmap_array(map_file(n)) for n in have if n in wanted}
    cameras = {n: cams[n] for n in depths}
    if json.loads(artifact.file("depth.json").read_text()).get("backend") != "cpu":  # COLMAP counts nothing
        return DepthMaps(artifact, cameras, depths, None, None, len(have))

    def counts(folder: str) -> dict[str, np.ndarray]:
        return {n: np.load(artifact.file(f"stereo/{folder}/{os.path.splitext(n)[0]}.npy")) for n in depths}

    return DepthMaps(artifact, cameras, depths, counts("confidence"), counts("seen_through"), len(have))


def space_needed(inputs, params: DepthParams, source) -> int:
    """Per training view: its photo, the photometric and filtered depth and the normals
    (20 bytes a pixel) at the depth resolution, and the fused cloud."""
    names = read_split(inputs["split"]).train
    sfm = read_sfm(inputs["sfm"])
    total = 0
    for n in names:
        c = sfm.cameras_by_name.get(n)
        if c is not None:
            s = min(params.scale, params.max_size / max(c.width, c.height)) if params.max_size > 0 else params.scale
            total += int(c.width * c.height * min(1.0, s) ** 2 * 24)
    return int(1.3 * total)


STAGE = Stage(
    name="depth",
    version="8",
    params=DepthParams,
    needs=("sfm", "split"),
    run=run,
    summary="multi-view stereo depth maps (CPU plane sweep or COLMAP patch match on CUDA)",
    exports=(("fused.ply", "fused.ply"),),
    isolated=True,
    space=space_needed,
)
