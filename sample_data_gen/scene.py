"""A synthetic room with textured objects, rendered by ray casting (Open3D RaycastingScene).

World frame: metres, z up, the floor at z = 0. Objects stand near the origin in front of
three walls; the training cameras move along a smooth arc in front of them, and the novel
test views sit off that arc (other heights and distances). Other camera paths: random
viewpoints in front of the objects (unordered), or a forward-facing grid (LLFF style,
its photos with the EXIF focal length a phone writes).

Textures are fractal noise without repetition (periodic textures defeat SIFT matching),
applied by triplanar projection so every surface gets detail at all scales; shading is
Lambertian with one directional light and cast shadows, so every view sees the same
radiance (no view-dependent effects). Each pixel averages 2x2 rays (anti-aliasing; one ray above 4 megapixels);
ground-truth depth is the z-depth of the ray through the pixel centre.

Output of `generate(out)`::

    out/images/view_000.png ...               training photos
    out/ground_truth_cameras.json             {name: {width, height, K, R_world_to_cam, t_world_to_cam, center}}
    out/depth/view_000.npy ...                (H, W) float32 z-depth in metres
    out/novel/images/novel_000.png ...        test views off the capture path
    out/novel/ground_truth_cameras.json
    out/scene_mesh.ply                        the true geometry (for mesh accuracy)
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.io.images import sample_bilinear
from pipeline.io.o3d import import_open3d

LIGHT_DIR = np.array([0.45, -0.55, 0.70]) / np.linalg.norm([0.45, -0.55, 0.70])
TEXTURE_SIZE = 2048
BAND_RAYS = 2_000_000  # rays cast at once when rendering (about 0.3 GB of working arrays)
AA_OFFSETS = ((0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75))  # 2x2 anti-aliasing, pixel units
AA_MAX_PIXELS = 4_000_000  # larger photos: one sample a pixel
TEXTURE_METRES = 12.0  # the texture spans 12 m, more than the room: no repetition
TARGET = np.array([0.0, 0.4, 0.55])
ROOM_HALF_WIDTH = 3.9  # the side walls' inner faces at x = -+3.9 m (walls 0.2 m thick)
CAMERA_WALL_MARGIN = 0.5  # random viewpoints stay this far inside them


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size {text!r}: expected WxH, e.g. 480x360") from None
    if w < 16 or h < 16:
        raise ValueError(f"size {text!r} is too small")
    return w, h


@dataclass
class Surface:
    mesh: object  # open3d.t.geometry.TriangleMesh
    base: np.ndarray  # (3,) base albedo
    mix: np.ndarray  # (3, 3) texture-to-colour mixing
    offset: np.ndarray  # (3,) texture-space offset in metres
    scale: float  # texture frequency multiplier


def _fractal_texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """(size, size, 3) float32 fractal noise in about [0, 1], mean 0.5, no period."""
    tex = np.zeros((size, size, 3), np.float32)
    amp, total = 1.0, 0.0
    cells = 4
    while cells <= size // 2:
        layer = rng.random((cells, cells, 3), dtype=np.float32)
        tex += amp * cv2.resize(layer, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.85
        cells *= 2
    tex /= total
    tex = (tex - tex.mean()) / (tex.std() + 1e-6) * 0.18 + 0.5
    return tex


def _scene(rng: np.random.Generator) -> list[Surface]:
    o3d = import_open3d()
    g = o3d.geometry.TriangleMesh

    def box(sx, sy, sz, x, y, z, rot_z=0.0):
        m = g.create_box(sx, sy, sz)
        m.translate((-sx / 2, -sy / 2, 0))
        m.rotate(o3d.geometry.get_rotation_matrix_from_xyz((0, 0, rot_z)), center=(0, 0, 0))
        return m.translate((x, y, z))

    parts = [
        # room: floor, back wall, side walls
        (box(10.0, 12.0, 0.1, 0, -1.0, -0.1), (0.55, 0.50, 0.45)),
        (box(10.0, 0.2, 6.0, 0, 3.6, 0), (0.62, 0.60, 0.55)),
        (box(0.2, 12.0, 6.0, -(ROOM_HALF_WIDTH + 0.1), -1.0, 0), (0.45, 0.55, 0.62)),
        (box(0.2, 12.0, 6.0, ROOM_HALF_WIDTH + 0.1, -1.0, 0), (0.60, 0.48, 0.42)),
        # objects
        (box(0.7, 0.7, 0.7, -1.1, 0.2, 0.0, 0.35), (0.75, 0.35, 0.25)),
        (box(0.45, 0.45, 1.5, 1.2, 1.0, 0.0, -0.5), (0.30, 0.45, 0.70)),
        (g.create_sphere(0.42, resolution=48).translate((0.15, -0.25, 0.42)), (0.35, 0.65, 0.35)),
        (g.create_cylinder(0.3, 1.0, resolution=64).translate((-0.3, 1.3, 0.5)), (0.80, 0.70, 0.30)),
        (g.create_torus(0.32, 0.1, 48, 24).translate((1.0, -0.45, 0.1)), (0.70, 0.30, 0.60)),
        (g.create_cone(0.3, 0.8, resolution=64).translate((-1.7, -0.6, 0.0)), (0.25, 0.60, 0.65)),
        (box(1.4, 0.5, 0.35, 0.1, 2.3, 0.0), (0.55, 0.40, 0.30)),
    ]
    surfaces = []
    for mesh, base in parts:
        mix = np.full((3, 3), 0.3) + rng.normal(0, 0.18, (3, 3)) + np.eye(3) * 0.25
        surfaces.append(
            Surface(
                o3d.t.geometry.TriangleMesh.from_legacy(mesh),
                np.asarray(base),
                mix,
                rng.uniform(-2.0, 2.0, 3),
                float(rng.uniform(0.8, 1.3)),
            )
        )
    return surfaces


PATHS = ("arc", "random", "forward")


def _cameras(views: int, novel: int, width: int, height: int, path: str = "arc", seed: int = 0) -> tuple[list[Camera], list[Camera]]:
    """Training and novel cameras. arc: a smooth arc in front of the objects (names in
    capture order); random: unordered viewpoints in front of them (positions, heights and
    aims drawn at random); forward: a forward-facing grid, LLFF style (every camera looks
    the same way, from a small rectangle), with the novel views inside it."""
    K = intrinsics(0.9 * width, 0.9 * width, width / 2, height / 2)
    up = np.array([0.0, 0.0, 1.0])

    def cam(angle_deg, radius, z, name, target_shift=(0.0, 0.0, 0.0)):
        a = np.radians(angle_deg)
        eye = TARGET + np.array([radius * np.sin(a), -radius * np.cos(a), 0.0])
        eye[2] = z
        R = look_at(eye, TARGET + np.asarray(target_shift), up)
        return Camera(K, R, -R @ eye, width, height, name)

    if path == "random":
        rng = np.random.default_rng(1_000 + seed)

        def draw(name):
            while True:  # far out to the side the eye would sit in or behind a side wall
                shift = (rng.uniform(-0.4, 0.4), rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2))
                c = cam(rng.uniform(-60, 60), rng.uniform(3.2, 5.0), rng.uniform(0.9, 2.1), name, shift)
                if abs(c.center[0]) <= ROOM_HALF_WIDTH - CAMERA_WALL_MARGIN:
                    return c

        return [draw(f"view_{i:03d}.png") for i in range(views)], [draw(f"novel_{i:03d}.png") for i in range(novel)]
    if path == "forward":
        rng = np.random.default_rng(2_000 + seed)
        cols = int(np.ceil(np.sqrt(views * 4 / 3)))
        rows = int(np.ceil(views / cols))

        def facing(x, z, name):
            eye = np.array([x, -3.4, z])
            R = look_at(eye, eye + np.array([0.0, 1.0, -0.12]), up)
            return Camera(K, R, -R @ eye, width, height, name)

        train = []
        for i in range(views):
            r, c = divmod(i, cols)
            x = -0.6 + 1.2 * c / max(cols - 1, 1) + rng.uniform(-0.03, 0.03)
            z = 1.15 + 0.7 * r / max(rows - 1, 1) + rng.uniform(-0.03, 0.03)
            train.append(facing(x, z, f"view_{i:03d}.png"))
        test = [facing(rng.uniform(-0.45, 0.45), rng.uniform(1.25, 1.75), f"novel_{i:03d}.png") for i in range(novel)]
        return train, test

    train = []
    for i in range(views):
        s = i / max(views - 1, 1)
        angle = -45.0 + 90.0 * s
        z = 1.45 + 0.25 * np.sin(2 * np.pi * s)
        shift = (0.25 * np.sin(3 * np.pi * s), 0.0, 0.1 * np.cos(2 * np.pi * s))
        train.append(cam(angle, 4.2 + 0.3 * np.cos(np.pi * s), z, f"view_{i:03d}.png", shift))
    test = []
    for i in range(novel):
        s = (i + 0.5) / max(novel, 1)
        angle = -38.0 + 76.0 * s
        z = 1.0 if i % 2 == 0 else 2.05
        test.append(cam(angle, 3.6 + 0.5 * (i % 3 == 0), z, f"novel_{i:03d}.png", (0.0, 0.0, -0.05)))
    return train, test


class Renderer:
    """Ray-casts the scene: colour with 2x2 anti-aliasing (up to AA_MAX_PIXELS) and z-depth
    at pixel centres."""

    def __init__(self, surfaces: list[Surface], texture: np.ndarray):
        o3d = import_open3d()
        self.surfaces = surfaces
        self.texture = texture
        self.scene = o3d.t.geometry.RaycastingScene()
        self.ids = [self.scene.add_triangles(s.mesh) for s in surfaces]
        self._o3d = o3d

    def _cast(self, origins: np.ndarray, dirs: np.ndarray) -> dict:
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        ans = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        return {k: ans[k].numpy() for k in ("t_hit", "geometry_ids", "primitive_normals")}

    def _shade(self, points: np.ndarray, normals: np.ndarray, geom: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        flip = np.sum(normals * dirs, axis=1) > 0
        normals = np.where(flip[:, None], -normals, normals)
        albedo = np.zeros_like(points)
        for sid, surf in zip(self.ids, self.surfaces):
            sel = geom == sid
            if not sel.any():
                continue
            albedo[sel] = self._albedo(points[sel], normals[sel], surf)
        # hard shadows from one directional light
        eps = 1e-3
        origin = points + normals * eps
        shadow = self._cast(origin, np.broadcast_to(LIGHT_DIR, origin.shape))
        lit = ~np.isfinite(shadow["t_hit"])
        lambert = np.clip(normals @ LIGHT_DIR, 0.0, 1.0) * lit
        return albedo * (0.32 + 0.68 * lambert)[:, None]

    def _albedo(self, p: np.ndarray, n: np.ndarray, surf: Surface) -> np.ndarray:
        q = (p + surf.offset) * surf.scale
        w = np.abs(n) ** 4
        w /= w.sum(axis=1, keepdims=True)
        tex = np.zeros_like(p)
        for axis, (a, b) in enumerate(((1, 2), (0, 2), (0, 1))):
            u = (q[:, a] / TEXTURE_METRES + 0.5) * TEXTURE_SIZE
            v = (q[:, b] / TEXTURE_METRES + 0.5) * TEXTURE_SIZE
            sample = sample_bilinear(self.texture, u, v, cv2.BORDER_REFLECT_101)
            tex += w[:, axis : axis + 1] * sample
        return np.clip(surf.base + (tex - 0.5) @ surf.mix.T * 1.4, 0.02, 0.98)

    def render(self, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        """Returns (H, W, 3) uint8 RGB and (H, W) float32 z-depth in metres (inf where empty).
        Colour is the mean of AA_OFFSETS samples a pixel up to AA_MAX_PIXELS, above that
        the pixel centre's (a pixel of a 12-megapixel view is finer than the textures)."""
        H, W = cam.height, cam.width
        aa = AA_OFFSETS if W * H <= AA_MAX_PIXELS else ()
        rgb = np.zeros((H, W, 3), np.uint8)
        depth = np.zeros((H, W), np.float32)
        # Bands of rows keep the rays of a 12-megapixel photo within memory.
        band = max(1, BAND_RAYS // ((len(aa) + 1) * W))
        for top in range(0, H, band):
            rows = slice(top, min(H, top + band))
            rgb[rows], depth[rows] = self._render_rows(cam, rows.start, rows.stop, aa)
        return rgb, depth

    def _render_rows(self, cam: Camera, top: int, bottom: int, aa: tuple) -> tuple[np.ndarray, np.ndarray]:
        """(bottom - top, W, 3) uint8 RGB and z-depth of the rows [top, bottom) of cam's photo,
        colour from the `aa` sample offsets (the pixel centre when empty)."""
        H, W = bottom - top, cam.width
        Kinv = np.linalg.inv(cam.K)
        center = cam.center
        # the anti-aliasing samples, then the pixel centres for depth, in one cast
        offsets = tuple(aa) + ((0.5, 0.5),)
        j, i = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(top, bottom, dtype=np.float64))
        pix = np.concatenate(
            [np.stack([(j + dx).ravel(), (i + dy).ravel(), np.ones(H * W)], axis=1) for dx, dy in offsets]
        )
        dirs = (pix @ Kinv.T) @ cam.R  # camera z = 1, so t_hit is the z-depth
        hit = self._cast(np.broadcast_to(center, dirs.shape), dirs)
        samples = max(1, len(aa))
        n_colour = samples * H * W
        t = hit["t_hit"][:n_colour]
        ok = np.isfinite(t)
        color = np.zeros((n_colour, 3))
        if ok.any():
            d = dirs[:n_colour][ok]
            pts = center + d * t[ok, None]
            normals = hit["primitive_normals"][:n_colour][ok].astype(np.float64)
            color[ok] = self._shade(pts, normals, hit["geometry_ids"][:n_colour][ok], d)
        color = color.reshape(samples, H, W, 3).mean(axis=0)
        depth = hit["t_hit"][-H * W :].reshape(H, W).astype(np.float32)
        rgb = np.clip(np.round(color * 255), 0, 255).astype(np.uint8)
        return rgb, depth


def _exif_focal(cam: Camera) -> bytes:
    """EXIF as a phone writes it: the focal length in mm on a sensor 6.4 mm wide with its
    focal-plane resolution, and the 35 mm equivalent (whole mm)."""
    from PIL import Image

    sensor_mm = 6.4
    px_per_mm = cam.width / sensor_mm
    exif = Image.Exif()
    ifd = exif.get_ifd(0x8769)
    ifd[0x920A] = float(cam.K[0, 0] / px_per_mm)  # FocalLength, mm
    ifd[0xA20E] = float(px_per_mm * 10)  # FocalPlaneXResolution, pixels per cm
    ifd[0xA210] = 3  # FocalPlaneResolutionUnit: cm
    ifd[0xA405] = int(round(cam.K[0, 0] * 43.2666 / np.hypot(cam.width, cam.height)))  # FocalLengthIn35mmFilm
    return exif.tobytes()


def _write_set(folder: Path, cams: list[Camera], renderer: Renderer, depth_dir: Path | None, exif: bool = False) -> None:
    (folder / "images").mkdir(parents=True, exist_ok=True)
    if depth_dir is not None:
        depth_dir.mkdir(parents=True, exist_ok=True)
    doc = {}
    # Each view is written as soon as it is rendered: a hundred 12-megapixel views and their
    # depth maps would not fit in memory together.
    with ThreadPoolExecutor(max_workers=max(1, min(4, os.cpu_count() or 1))) as pool:
        for cam, (rgb, depth) in zip(cams, pool.map(renderer.render, cams)):
            _write_view(folder, cam, rgb, depth, depth_dir, exif)
            d = cam.to_json()
            d.pop("name")
            doc[cam.name] = d
    (folder / "ground_truth_cameras.json").write_text(json.dumps(doc, indent=1))


def _write_view(folder: Path, cam: Camera, rgb: np.ndarray, depth: np.ndarray, depth_dir: Path | None, exif: bool) -> None:
    """The photo (with phone-like EXIF if asked) under folder/images and its depth map."""
    if exif:
        from PIL import Image

        Image.fromarray(rgb).save(folder / "images" / cam.name, exif=_exif_focal(cam))
    else:
        cv2.imwrite(str(folder / "images" / cam.name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if depth_dir is not None:
        np.save(depth_dir / (Path(cam.name).stem + ".npy"), depth)


def scene_renderer(seed: int = 0) -> Renderer:
    """The ray-caster of the room scene that `generate` draws for `seed` (its texture and
    surfaces), to render any camera of it in the true frame."""
    rng = np.random.default_rng(seed)
    texture = _fractal_texture(rng, TEXTURE_SIZE)
    return Renderer(_scene(rng), texture)


def generate(out, views: int = 32, novel: int = 8, width: int = 480, height: int = 360, seed: int = 0, path: str = "arc") -> Path:
    """Write a synthetic capture to `out` (see the module docstring), the cameras on `path`
    (PATHS, see _cameras). Deterministic for a seed."""
    if views < 3:
        raise ValueError("views must be >= 3")
    if path not in PATHS:
        raise ValueError(f"path {path!r}: expected one of {', '.join(PATHS)}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    renderer = scene_renderer(seed)
    surfaces = renderer.surfaces
    train, test = _cameras(views, novel, width, height, path, seed)
    # a forward-facing capture barely constrains the focal length (a small baseline, one
    # direction), so its photos carry the EXIF focal length a phone would write
    exif = path == "forward"
    _write_set(out, train, renderer, out / "depth", exif)
    if novel > 0:
        _write_set(out / "novel", test, renderer, None, exif)
    o3d = import_open3d()
    legacy = o3d.geometry.TriangleMesh()
    for s in surfaces:
        legacy += s.mesh.to_legacy()
    o3d.io.write_triangle_mesh(str(out / "scene_mesh.ply"), legacy)
    return out
