"""depth: per-view depth maps by multi-view stereo, in COLMAP's dense workspace layout.

Backends: ``cpu`` (pipeline.mvs: torch plane sweep + geometric consistency), ``colmap``
(pycolmap.patch_match_stereo, which needs CUDA), ``auto`` (colmap where pycolmap has CUDA).
Only training views (the split stage) are reconstructed and used as sources.

Output (a COLMAP dense workspace, so pycolmap.stereo_fusion and COLMAP's tools read it)::

    images/<name>                         training images at the depth resolution
    sparse/                               the model with cameras rescaled to it
    stereo/depth_maps/<name>.geometric.bin    filtered z-depth (0 = none), W&H&C& header
    stereo/depth_maps/<name>.photometric.bin  before the consistency filter
    stereo/normal_maps/<name>.geometric.bin   camera-frame normals
    stereo/confidence/<name>.npy          (H, W) uint8 count of consistent views
    preview/<stem>.png                    coloured depth for people
    fused.ply                             pycolmap.stereo_fusion of the geometric maps
    depth.json                            per view: sources, depth range, kept share
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import cv2
import numpy as np

from ..camera import Camera, cameras_from_reconstruction
from ..colmap_io import model_points, point_visibility, read_model
from ..dag import Stage, StageContext
from ..colmap_dense import read_colmap_array, write_colmap_array
from .split import read_split

BACKENDS = ("auto", "cpu", "colmap")


@dataclass(frozen=True)
class DepthParams:
    """scale: depth resolution as a fraction of the undistorted image size (then capped at
    max_size on the longest side). num_depths: plane-sweep hypotheses. window: NCC window
    (pixels, odd). num_sources: source views per reference. min_triangulation_deg: sources
    seeing the shared points at a smaller median angle are not used. min_ncc,
    min_texture_std: photometric filter. max_reproj_px, max_rel_depth, min_consistent:
    geometric-consistency filter, checked against the consistency_views nearest views. fuse: run pycolmap.stereo_fusion to fused.ply."""

    backend: str = "auto"
    scale: float = 1.0
    max_size: int = 800
    num_depths: int = 160
    window: int = 7
    num_sources: int = 5
    min_triangulation_deg: float = 2.0
    min_ncc: float = 0.3
    min_texture_std: float = 0.004
    max_reproj_px: float = 1.0
    max_rel_depth: float = 0.01
    consistency_views: int = 10
    min_consistent: int = 3
    fuse: bool = True

    def __post_init__(self):
        if self.backend not in BACKENDS:
            raise ValueError(f"depth.backend must be one of {', '.join(BACKENDS)}")
        if not 0 < self.scale <= 1:
            raise ValueError("depth.scale must be in (0, 1]")
        if self.window < 3 or self.window % 2 == 0:
            raise ValueError("depth.window must be an odd number >= 3")
        if self.num_depths < 8:
            raise ValueError("depth.num_depths must be >= 8")


def select_sources(rec, names: list[str], cams: dict[str, Camera], p: DepthParams) -> dict[str, list[str]]:
    """Per reference view, up to num_sources views: many shared SfM points seen at a
    median triangulation angle of at least min_triangulation_deg (score = shared points
    x min(angle / 10 deg, 1))."""
    xyz, _, _ = model_points(rec)
    vis = {n: set(v.tolist()) for n, v in point_visibility(rec).items()}
    out = {}
    for ref in names:
        scored = []
        for other in names:
            if other == ref:
                continue
            shared = np.array(sorted(vis.get(ref, set()) & vis.get(other, set())), int)
            if len(shared) < 10:
                continue
            a = xyz[shared] - cams[ref].center
            b = xyz[shared] - cams[other].center
            cos = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12)
            angle = float(np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))))
            if angle < p.min_triangulation_deg:
                continue
            scored.append((len(shared) * min(angle / 10.0, 1.0), other))
        out[ref] = [o for _, o in sorted(scored, reverse=True)[: p.num_sources]]
    return out


def depth_range(cam: Camera, pts: np.ndarray) -> tuple[float, float] | None:
    if len(pts) < 10:
        return None
    _, z = cam.project(pts)
    z = z[z > 0]
    if len(z) < 10:
        return None
    lo, hi = np.percentile(z, 1), np.percentile(z, 99)
    return float(lo * 0.8), float(hi * 1.25)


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

    sfm = ctx.inputs["sfm"]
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
        img = cv2.imread(str(sfm.file("images/" + n)), cv2.IMREAD_COLOR)
        c = cams[n]
        if img.shape[1] != c.width or img.shape[0] != c.height:
            img = cv2.resize(img, (c.width, c.height), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(ctx.out / "images" / n), img)
    small.write_binary(str(ctx.out / "sparse"))
    return cams


def _run_colmap(ctx: StageContext, names: list[str], sources: dict[str, list[str]], p: DepthParams) -> None:
    import pycolmap

    stereo = ctx.out / "stereo"
    stereo.mkdir(exist_ok=True)
    with open(stereo / "patch-match.cfg", "w") as f:
        for n in names:
            f.write(f"{n}\n{', '.join(sources[n]) if sources[n] else '__auto__, 20'}\n")
    with open(stereo / "fusion.cfg", "w") as f:
        f.write("".join(f"{n}\n" for n in names))
    opts = pycolmap.PatchMatchOptions()
    opts.window_radius = p.window // 2
    opts.filter_min_num_consistent = p.min_consistent
    task = ctx.progress.task("COLMAP patch match (CUDA)", None)
    pycolmap.patch_match_stereo(str(ctx.out), options=opts)
    task.done()


def run(ctx: StageContext) -> dict:
    import pycolmap
    import torch

    from ..mvs import SweepOptions, geometric_filter, normals_from_depth, plane_sweep

    p: DepthParams = ctx.params
    torch.set_num_threads(os.cpu_count() or 1)
    sfm = ctx.inputs["sfm"]
    train = read_split(ctx.inputs["split"])["train"]
    rec = read_model(sfm.file("sparse/0"))
    full = {c.name: c for c in cameras_from_reconstruction(rec)}
    names = [n for n in train if n in full]
    cams = _write_workspace(ctx, rec, names, p)
    sources = select_sources(rec, names, full, p)
    xyz, _, _ = model_points(rec)
    vis = point_visibility(rec)
    backend = p.backend if p.backend != "auto" else ("colmap" if pycolmap.has_cuda else "cpu")
    stereo = ctx.out / "stereo"
    for sub in ("depth_maps", "normal_maps", "confidence"):
        (stereo / sub).mkdir(parents=True, exist_ok=True)
    info: dict[str, dict] = {}
    skipped = [n for n in names if not sources[n]]
    for n in skipped:
        ctx.warn(f"{n}: no usable source views (too few shared points or too small a baseline); no depth map")
        info[n] = {"sources": [], "skipped": True}
    names_ok = [n for n in names if sources[n]]

    if backend == "colmap":
        _run_colmap(ctx, names_ok, sources, p)
        photometric = {n: read_colmap_array(stereo / "depth_maps" / f"{n}.photometric.bin") for n in names_ok if (stereo / "depth_maps" / f"{n}.photometric.bin").exists()}
        filtered = {n: read_colmap_array(stereo / "depth_maps" / f"{n}.geometric.bin") for n in names_ok if (stereo / "depth_maps" / f"{n}.geometric.bin").exists()}
        counts = {n: (filtered[n] > 0).astype(np.uint8) for n in filtered}
    else:
        opt = SweepOptions(num_depths=p.num_depths, window=p.window, min_ncc=p.min_ncc, min_texture_std=p.min_texture_std)
        grays = {n: _gray(ctx.out / "images" / n) for n in names}
        photometric = {}
        task = ctx.progress.task("plane sweep", len(names_ok) * p.num_depths)
        for n in names_ok:
            rng = depth_range(full[n], xyz[vis.get(n, np.zeros(0, int))])
            if rng is None:
                ctx.warn(f"{n}: too few SfM points to bound the depth range; no depth map")
                info[n] = {"sources": sources[n], "skipped": True}
                task.advance(p.num_depths)
                continue
            d, _ = plane_sweep(cams[n], grays[n], [(cams[s], grays[s]) for s in sources[n]], rng, opt, progress=task.advance)
            photometric[n] = d
            info[n] = {"sources": sources[n], "depth_range": list(rng)}
        task.done()
        # consistency is checked against the nearest views that have a depth map
        neighbours = {
            n: sorted((o for o in photometric if o != n), key=lambda o: np.linalg.norm(full[o].center - full[n].center))[: p.consistency_views]
            for n in photometric
        }
        filtered, counts = geometric_filter(cams, photometric, neighbours, p.max_reproj_px, p.max_rel_depth, p.min_consistent)

    (ctx.out / "preview").mkdir()
    kept_total, pix_total = 0, 0
    for n, d in filtered.items():
        write_colmap_array(stereo / "depth_maps" / f"{n}.geometric.bin", d)
        if n in photometric:
            write_colmap_array(stereo / "depth_maps" / f"{n}.photometric.bin", photometric[n])
        write_colmap_array(stereo / "normal_maps" / f"{n}.geometric.bin", normals_from_depth(cams[n], d))
        np.save(stereo / "confidence" / f"{os.path.splitext(n)[0]}.npy", counts[n])
        cv2.imwrite(str(ctx.out / "preview" / f"{os.path.splitext(n)[0]}.png"), colorize(d))
        kept = float(np.mean(d > 0))
        info.setdefault(n, {})["kept_share"] = kept
        kept_total += int(np.count_nonzero(d > 0))
        pix_total += d.size
    with open(stereo / "fusion.cfg", "w") as f:
        f.write("".join(f"{n}\n" for n in filtered))
    fused_points = 0
    if p.fuse and filtered:
        task = ctx.progress.task("stereo fusion", None)
        fopts = pycolmap.StereoFusionOptions()
        fopts.min_num_pixels = max(2, min(5, p.min_consistent + 1))
        fused = pycolmap.stereo_fusion(str(ctx.out / "fused.ply"), str(ctx.out), input_type="geometric", options=fopts, output_type="PLY")
        fused_points = int(fused.num_points3D()) if hasattr(fused, "num_points3D") else 0
        task.done()
    share = kept_total / max(pix_total, 1)
    (ctx.out / "depth.json").write_text(json.dumps({"backend": backend, "views": info, "kept_share": share, "fused_points": fused_points}, indent=1))
    ctx.info(f"{len(filtered)} depth maps ({backend}), {share:.0%} of pixels kept, {fused_points} fused points")
    return {"backend": backend, "views": len(filtered), "kept_share": share, "fused_points": fused_points}


def load_depths(artifact) -> tuple[dict[str, Camera], dict[str, np.ndarray]]:
    """Cameras (at the depth resolution) and filtered depth maps of a depth artifact."""
    cams = {c.name: c for c in cameras_from_reconstruction(read_model(artifact.file("sparse")))}
    out = {}
    for n in cams:
        f = artifact.file(f"stereo/depth_maps/{n}.geometric.bin")
        if f.exists():
            out[n] = read_colmap_array(f)
    return {n: cams[n] for n in out}, out


STAGE = Stage(
    name="depth",
    version="2",
    params=DepthParams,
    needs=("sfm", "split"),
    run=run,
    summary="multi-view stereo depth maps (CPU plane sweep or COLMAP patch match on CUDA)",
    exports=(("fused.ply", "fused.ply"),),
)
