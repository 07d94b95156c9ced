"""mpi: multiplane images (Zhou et al. 2018, "Stereo Magnification"; Mildenhall et al.
2019, "Local Light Field Fusion") fitted to the training photos.

`references` reference cameras are chosen among the training views (farthest-point
sampling of their centres, from the one nearest their centroid); each gets an MPI of
`planes` fronto-parallel planes, uniform in inverse depth between near and far bounds
from the SfM points it sees (robust percentiles, widened by `depth_margin`), on its image
grid at `max_size` pixels widened by `pad` on every side. Each MPI is initialised from the
plane sweep of its `neighbors` nearest training views, with the reference's own surface
(`surface_alpha`) put in where it is known: the fused mesh (the mesh stage) ray-cast through
the MPI's grid, the reference's depth map where the mesh misses (`surface`; the stage
reads the mesh, and the depth maps, only where they seed it), its outlines moved onto the
reference photo's edges (`surface_snap`, edges.py); then optimised
on those views (fit.py: L1 + SSIM, total variation and sparsity priors on alpha; plane
pixels fainter than `prune_alpha` made transparent two thirds into the fit; then
`colour_sweeps` least-squares sweeps over the colours). A capture whose views turn more
than `max_spread_deg` from their mean direction is not forward-facing: the stage warns
and names the methods made for it.

Output: `mpi_<k>.npz` per MPI with planes (D, H, W, 4) uint8 premultiplied RGBA, depths
(D,) and confidence (D, H, W) uint8, which the renderer's blend weighs: how surely the
reference saw each plane pixel (planes.reference_confidence) times how well the fitted MPI
reproduces its training views there (fit.plane_residuals, falling by 1/e per
`residual_scale` of error); `mpi.json` with the reference
cameras (widened grid), the training views each used, the share of each grid seeded with
a surface and the fit's losses;
`planes/mpi_<k>/plane_<i>.png` (straight-alpha RGBA, exported to out/mpi/planes/) with
`planes/mpi_<k>/planes.json` (each plane's depth).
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
from ...geometry.view_selection import spread_cameras
from ...render import BACKGROUND_HELP, BackgroundChoice, background_rgb
from ...stages.depth import DepthMaps, read_depth
from ...stages.ingest import read_manifest
from ...stages.sfm import read_sfm
from ...stages.split import read_split


@dataclass(frozen=True)
class MpiParams(Params):
    references: int = param(5, "MPIs, each in a reference camera chosen among the training views and fitted to its nearest ones", ge=1)
    planes: int = param(32, "planes per MPI, uniform in inverse depth", ge=2, le=256)
    max_size: int = param(480, "MPI image size: the reference camera's at most this many pixels on its longest side", ge=32)
    pad: float = param(0.15, "the planes reach this share of the image beyond the reference's frame on every side", ge=0, le=1)
    depth_margin: float = param(0.15, "near and far bounds widened by this share of the inverse-depth range of the SfM points", ge=0)
    neighbors: int = param(10, "training views each MPI is fitted to (its nearest)", ge=1)
    surface: Literal["mesh", "depth"] = param("mesh", "where each reference's surface comes from: mesh, the fused mesh (the mesh stage) ray-cast through the MPI's grid (the pad too), its depth map where the mesh misses; depth, its depth map (the depth stage) alone")
    surface_snap: int = param(7, "where the reference's surface jumps in depth, its pixels near the jump take the weighted median of the inverse depths within this many pixels, weighted by colour likeness in the reference photo: the outline moved onto the photo's edge (0: the surface as it is)", ge=0)
    surface_alpha: float = param(0.9, "where the reference's surface is known (`surface`), the two planes either side of it start at this alpha together (shared by the surface's nearness to each in inverse depth) with the photo's colour and those in front of it transparent, soft enough for the fit to undo where the depth is wrong (0: the plane sweep alone)", ge=0, lt=1)
    iterations: int = param(60, "gradient steps per MPI after its initialisation, one training view each", ge=0)
    lr: float = param(0.05, "Adam learning rate of the logits (decays to a tenth)", gt=0)
    colour_sweeps: int = param(2, "least-squares sweeps over the plane colours after the gradient steps, the alphas held (0: none)", ge=0)
    colour_prior: float = param(4.0, "each colour sweep's pull towards the fitted colour, worth this many training views: plane pixels few views see move less (0: the full least-squares step)", ge=0)
    lambda_ssim: float = param(0.2, "loss = (1 - l) L1 + l (1 - SSIM)", ge=0, le=1)
    lambda_tv: float = param(0.01, "weight of the total variation of alpha (smooth layers)", ge=0)
    lambda_sparsity: float = param(0.002, "weight of a (1 - a): alpha near 0 or 1 (no fog)", ge=0)
    residual_scale: float = param(0.02, "a plane pixel's blend confidence falls by 1/e per this much of its MPI's fit residual there (mean absolute error of its training views, RGB in [0, 1]; 0: not used)", ge=0)
    prune_alpha: float = param(0.1, "plane pixels fainter than this alpha two thirds into the fit are made transparent and the fit goes on without them (faster rendering; 0: none)", ge=0, lt=1)
    max_spread_deg: float = param(35.0, "views turning more than this from their mean direction make the capture not forward-facing (a warning)", gt=0)
    background: BackgroundChoice = param("auto", BACKGROUND_HELP)
    seed: int = param(0, "random seed of the view order")


def direction_spread_deg(cams: list[Camera]) -> float:
    """The largest angle in degrees between a view direction and their mean."""
    f = np.array([c.forward for c in cams])
    mean = f.mean(0)
    mean /= max(np.linalg.norm(mean), 1e-12)
    return float(np.degrees(np.arccos(np.clip(f @ mean, -1, 1))).max())


def mesh_surface(scene, cam: Camera, fallback: np.ndarray) -> np.ndarray:
    """(h, w) float32 z-depth in `cam` of the mesh in `scene` (an Open3D RaycastingScene,
    pipeline.geometry.raycast), `fallback` (h, w) where no triangle meets the pixel's ray."""
    from ...geometry.raycast import cast_rays

    z = cast_rays(scene, cam)[0].reshape(cam.height, cam.width)
    return np.where(np.isfinite(z), z, fallback).astype(np.float32)


@dataclass
class ReferenceSurfaces:
    """The surface each reference view sees, which seeds its MPI: its depth map, or where
    there is a mesh the mesh ray-cast through the MPI's grid, the depth map where the mesh
    misses. The fused mesh is the consensus of every view's depth map: without one view's
    outliers at depth edges, closed over its holes, and reaching into the pad beyond the
    reference's frame, where its depth map has nothing."""

    depth: DepthMaps
    """the depth stage's maps of (at least) the reference views"""
    mesh: object | None = None
    """the mesh stage's fused mesh as an Open3D RaycastingScene, or None"""

    @classmethod
    def read(cls, inputs: dict[str, Artifact], names: list[str]) -> "ReferenceSurfaces":
        """The named views' depth maps (the depth artifact) and, where `inputs` hold a mesh
        artifact, its mesh (the stage's inputs hold what surface_needs names)."""
        depth = read_depth(inputs["depth"], names=names)
        if "mesh" not in inputs:
            return cls(depth)
        from ...geometry.raycast import raycasting_scene
        from ..mesh.stage import read_mesh

        mesh = read_mesh(inputs["mesh"], with_atlas=False)
        return cls(depth, raycasting_scene(mesh.vertices, mesh.faces))

    def on_grid(self, grid) -> np.ndarray | None:
        """(H, W) z-depth (0 = unknown) of the surface the reference view (the grid camera's
        name) sees, on the grid's pixels (pipeline.methods.mpi.planes.PlaneGrid); None where
        neither its depth map nor a mesh knows it."""
        from .fit import depth_on_grid

        cam = grid.camera
        d = self.depth.depths.get(cam.name)
        if d is None and self.mesh is None:
            return None
        known = depth_on_grid(grid, self.depth.cameras[cam.name], d) if d is not None else np.zeros((cam.height, cam.width), np.float32)
        return known if self.mesh is None else mesh_surface(self.mesh, cam, known)


def fit_mpi(sfm, cams: list[Camera], r: int, p: MpiParams, background: np.ndarray, seed: int,
            surfaces: ReferenceSurfaces | None = None, progress=None):
    """Fit the MPI of reference camera cams[r] to its p.neighbors nearest training views,
    its surface seeded from `surfaces` (None, or none known for the reference: the plane
    sweep alone). Returns (Mpi, (D, 4, H, W) straight RGBA in [0, 1], info dict), or None
    where the reference sees too few SfM points to bound the planes. progress(step, loss)
    per step."""
    import torch

    from .edges import snap_to_photo_edges
    from .fit import (FitOptions, MpiModel, fit, photo_on_grid, plane_residuals, plane_sweep_init, seed_surface, view_grids,
                      working_camera)
    from .planes import Mpi, PlaneGrid, plane_bounds, residual_trust

    xyz = sfm.points[0]
    ref = working_camera(cams[r], p.max_size)
    bounds = plane_bounds(ref, xyz[sfm.visibility.get(ref.name, np.zeros(0, int))], p.depth_margin)
    if bounds is None:
        return None
    pad = int(round(p.pad * max(ref.width, ref.height)))
    grid = PlaneGrid.around(ref, bounds[0], bounds[1], p.planes, pad)
    centers = np.array([c.center for c in cams])
    names = [cams[i].name for i in np.argsort(np.linalg.norm(centers - cams[r].center, axis=1))[: p.neighbors]]
    views = list(sfm.iter_views(names, max_size=p.max_size))
    opts = FitOptions(iterations=p.iterations, lr=p.lr, lambda_ssim=p.lambda_ssim, lambda_tv=p.lambda_tv,
                      lambda_sparsity=p.lambda_sparsity, prune_alpha=p.prune_alpha,
                      colour_sweeps=p.colour_sweeps, colour_prior=p.colour_prior, seed=seed)
    init = plane_sweep_init(grid, views, opts.init_temperature, opts.init_window)
    seeded = 0.0
    surface = surfaces.on_grid(grid) if surfaces is not None and p.surface_alpha > 0 else None
    if surface is not None:
        photo_cam, photo = next((c, img) for c, img in views if c.name == ref.name)
        seen, colour = photo_on_grid(grid, photo_cam, photo)
        surface = snap_to_photo_edges(surface, colour, seen, p.surface_snap)
        seeded = float(seed_surface(init, grid, surface, seen, colour, p.surface_alpha).mean())
    model = MpiModel(grid, init)
    grids = view_grids(grid, views)
    losses = fit(model, views, background, opts, progress=progress, grids=grids)
    trust = residual_trust(plane_residuals(model, views, background, grids), p.residual_scale)
    del grids  # the views' coordinates (tens of MB each), freed before the planes are packed
    with torch.no_grad():
        rgba = model.rgba().numpy()
    info = {"reference": ref.name, "camera": grid.camera.to_json(), "near": bounds[0], "far": bounds[1], "views": names,
            "seeded_share": seeded,
            "final_loss": float(np.mean(losses[-50:])) if losses else None, "losses": losses[:: max(1, len(losses) // 200)]}
    return Mpi.from_rgba(grid, rgba, pad, trust), rgba, info


def _export_planes(folder, mpi, rgba: np.ndarray) -> None:
    """plane_<i>.png (straight-alpha RGBA) and planes.json of one MPI."""
    import cv2

    folder.mkdir(parents=True)
    for i in range(len(rgba)):
        straight = np.concatenate([rgba[i, :3], rgba[i, 3:4]], 0).transpose(1, 2, 0)
        png = np.clip(np.round(straight * 255), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / f"plane_{i:03d}.png"), cv2.cvtColor(png, cv2.COLOR_RGBA2BGRA))
    (folder / "planes.json").write_text(json.dumps({
        "camera": mpi.grid.camera.to_json(), "depths": mpi.grid.depths.tolist(),
        "layout": "plane_<i>.png, i = 0 nearest; straight (not premultiplied) alpha; planes z = depth in the camera's frame (OpenCV axes)",
    }, indent=1))


def run(ctx: StageContext) -> dict:
    import os

    import torch

    p: MpiParams = ctx.params
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    sfm = read_sfm(ctx.inputs["sfm"])
    train = read_split(ctx.inputs["split"]).train
    cams = [c for c in sfm.cameras if c.name in set(train)]
    if not cams:
        raise InputError("mpi: no training views (every view is held out)")
    spread = direction_spread_deg(cams)
    if spread > p.max_spread_deg:
        ctx.warn(
            f"the views turn up to {spread:.0f} deg from their mean direction: this capture is not forward-facing, and MPIs "
            "cover forward-facing captures; the Gaussians (--method gs) or the mesh (--method mesh) suit it better"
        )
    background = background_rgb(p.background, read_manifest(ctx.inputs["ingest"]).background)
    references = spread_cameras(cams, p.references)
    # the surfaces come from the inputs surface_needs plans, where it plans any
    surfaces = ReferenceSurfaces.read(ctx.inputs, [cams[r].name for r in references]) if "depth" in ctx.inputs else None
    info = {"mpis": [], "direction_spread_deg": spread, "background": background.tolist()}
    for k, r in enumerate(ctx.progress.track(references, "fitting multiplane images")):
        task = ctx.progress.task(f"MPI {k + 1}: {p.iterations} steps", p.iterations)
        fitted = fit_mpi(sfm, cams, r, p, background, p.seed + k, surfaces,
                         progress=lambda step, loss: task.advance(1, f"MPI {k + 1}: loss {loss:.4f}"))
        task.done()
        if fitted is None:
            ctx.warn(f"reference {cams[r].name}: too few SfM points to bound the planes; skipped")
            continue
        mpi, rgba, mpi_info = fitted
        n = len(info["mpis"])
        np.savez_compressed(ctx.out / f"mpi_{n}.npz", planes=mpi.planes, depths=mpi.grid.depths, confidence=mpi.confidence)
        _export_planes(ctx.out / "planes" / f"mpi_{n}", mpi, rgba)
        info["mpis"].append(mpi_info)
    if not info["mpis"]:
        raise InputError("mpi: no MPI could be fitted (no reference camera sees enough SfM points)")
    (ctx.out / "mpi.json").write_text(json.dumps(info, indent=1))
    ctx.info(f"{len(info['mpis'])} MPI(s) of {p.planes} planes; views spread {spread:.0f} deg")
    return {"mpis": len(info["mpis"]), "direction_spread_deg": spread}


def read_mpis(artifact: Artifact):
    """The MPIs of an mpi artifact (pipeline.methods.mpi.planes.Mpi) and its background."""
    from .planes import Mpi, PlaneGrid

    info = json.loads(artifact.file("mpi.json").read_text())
    out = []
    for k, m in enumerate(info["mpis"]):
        with np.load(artifact.file(f"mpi_{k}.npz")) as z:
            out.append(Mpi(PlaneGrid(Camera.from_json(m["camera"]), z["depths"]), z["planes"], z["confidence"]))
    return out, np.asarray(info["background"], np.float32)


def space_needed(inputs, params: MpiParams, source) -> int:
    """Per MPI its planes twice over (the npz and the PNGs, each at most raw RGBA) and its
    confidence (a byte a plane pixel), on a square grid of max_size widened by pad on
    every side."""
    side = params.max_size * (1 + 2 * params.pad)
    return int(params.references * params.planes * side * side * (4 * 2 + 1))


def surface_needs(p: MpiParams) -> tuple[str, ...]:
    """The stages an mpi run reads: the depth maps and the mesh only where its surfaces
    come from them."""
    base = ("sfm", "split", "ingest")
    if p.surface_alpha <= 0:
        return base
    return base + (("depth", "mesh") if p.surface == "mesh" else ("depth",))


STAGE = Stage(
    name="mpi",
    version="9",
    params=MpiParams,
    needs=("sfm", "split", "ingest", "depth", "mesh"),
    run=run,
    summary="multiplane images in one or more reference cameras, seeded with the fused mesh's surface and fitted to the training photos",
    exports=(("planes", "planes"),),
    space=space_needed,
    needs_for=surface_needs,
)
