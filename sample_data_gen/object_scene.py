"""A synthetic object capture: a printed box on a plain white background, photographed all
round at two heights, the photo names not in capture order.

The box (world frame: metres, z up, the box standing on z = 0 at the origin) carries the
same print on opposite faces (front and back, left and right), mapped so that turning the
box by 180 deg about z leaves every side looking the same: from the sides alone, views of
opposite sides are indistinguishable, as with a carton or a can. Only the top carries a
print without that symmetry, and both camera rings look down on it. The ground and the
background are plain white (a light tent): no texture, no shadow. Shading is Lambertian
with one light from above.

`generate_object(out)` writes the same layout as `generate` (images/, depth/,
ground_truth_cameras.json, novel/, scene_mesh.ply).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.io.images import sample_bilinear
from pipeline.io.o3d import import_open3d

from .scene import _fractal_texture

BOX = np.array([0.6, 0.4, 0.5])  # width (x), depth (y), height (z), metres
TARGET = np.array([0.0, 0.0, 0.22])
LIGHT_DIR = np.array([0.25, -0.15, 0.95]) / np.linalg.norm([0.25, -0.15, 0.95])
WHITE = 0.97
PRINT_SIZE = 1024


def _prints(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """(S, S, 3) float prints: "side_a" (front and back), "side_b" (left and right), "top"."""
    out = {}
    for name, base in (("side_a", (0.75, 0.30, 0.20)), ("side_b", (0.20, 0.40, 0.75)), ("top", (0.30, 0.65, 0.30))):
        tex = _fractal_texture(rng, PRINT_SIZE)
        mix = np.full((3, 3), 0.3) + rng.normal(0, 0.2, (3, 3)) + np.eye(3) * 0.3
        out[name] = np.clip(np.asarray(base) + (tex - 0.5) @ mix.T * 1.6, 0.03, 0.95).astype(np.float32)
    return out


def _face_uv(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per hit point on the box: which print (0 side_a, 1 side_b, 2 top) and its (u, v) in
    [0, 1], with u running left to right as seen from outside the face and v downwards,
    so that faces opposite each other show the print the same way round."""
    hw, hd, h = BOX[0] / 2, BOX[1] / 2, BOX[2]
    face = np.full(len(p), 2)
    u = (p[:, 0] + hw) / BOX[0]
    v = (p[:, 1] + hd) / BOX[1]
    ax = np.argmax(np.abs(n), axis=1)
    side_y = ax == 1  # front (-y) and back (+y)
    side_x = ax == 0  # left (-x) and right (+x)
    sgn = np.sign(n[np.arange(len(n)), ax])
    face[side_y] = 0
    face[side_x] = 1
    vz = 1.0 - p[:, 2] / h
    # front (normal -y) seen from -y: right is +x; back (normal +y): right is -x
    u = np.where(side_y, np.where(sgn < 0, (p[:, 0] + hw) / BOX[0], (hw - p[:, 0]) / BOX[0]), u)
    # left (normal -x) seen from -x: right is -y; right face (normal +x): right is +y
    u = np.where(side_x, np.where(sgn < 0, (hd - p[:, 1]) / BOX[1], (p[:, 1] + hd) / BOX[1]), u)
    v = np.where(side_y | side_x, vz, v)
    return face, np.clip(u, 0, 1), np.clip(v, 0, 1)


class ObjectRenderer:
    """Ray-casts the box and the ground: colour with 2x2 anti-aliasing, z-depth at pixel
    centres (inf where a ray sees only the white background)."""

    def __init__(self, prints: dict[str, np.ndarray]):
        o3d = import_open3d()
        box = o3d.geometry.TriangleMesh.create_box(*BOX).translate((-BOX[0] / 2, -BOX[1] / 2, 0.0))
        ground = o3d.geometry.TriangleMesh.create_box(40.0, 40.0, 0.01).translate((-20.0, -20.0, -0.01))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.box_id = self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
        self.ground_id = self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(ground))
        self.prints = [prints["side_a"], prints["side_b"], prints["top"]]
        self.meshes = box + ground
        self._o3d = o3d

    def render(self, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB on the white background, (H, W) float32 ray depth."""
        color, on_box, depth = self._samples(cam)
        rgb = np.clip(np.round(color.mean(axis=0) * 255), 0, 255).astype(np.uint8)
        return rgb, depth

    def render_rgba(self, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 4) uint8 RGBA of the box alone (alpha: the share of the pixel it covers,
        colour: its mean where it covers some), (H, W) float32 ray depth. Over the scene's
        white (WHITE) it is `render`'s photo."""
        color, on_box, depth = self._samples(cam)
        cover = on_box.sum(axis=0)
        straight = np.where(cover[..., None] > 0, (color * on_box[..., None]).sum(axis=0) / np.maximum(cover, 1)[..., None], WHITE)
        alpha = cover / on_box.shape[0]
        rgba = np.concatenate([straight, alpha[..., None]], axis=2)
        return np.clip(np.round(rgba * 255), 0, 255).astype(np.uint8), depth

    def _samples(self, cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Four anti-aliasing samples a pixel: (4, H, W, 3) colour (white off the box), (4,
        H, W) whether each hits the box; and the (H, W) ray depth through pixel centres."""
        H, W = cam.height, cam.width
        offsets = ((0.25, 0.25), (0.75, 0.25), (0.25, 0.75), (0.75, 0.75), (0.5, 0.5))
        j, i = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        pix = np.concatenate([np.stack([(j + dx).ravel(), (i + dy).ravel(), np.ones(H * W)], axis=1) for dx, dy in offsets])
        dirs = (pix @ np.linalg.inv(cam.K).T) @ cam.R
        rays = np.concatenate([np.broadcast_to(cam.center, dirs.shape), dirs], axis=1).astype(np.float32)
        hit = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        t, geom = hit["t_hit"].numpy(), hit["geometry_ids"].numpy()
        normals = hit["primitive_normals"].numpy().astype(np.float64)
        n_aa = 4 * H * W
        color = np.full((n_aa, 3), WHITE)
        on_box = np.isfinite(t[:n_aa]) & (geom[:n_aa] == self.box_id)
        if on_box.any():
            p = cam.center + dirs[:n_aa][on_box] * t[:n_aa][on_box, None]
            n = normals[:n_aa][on_box]
            face, u, v = _face_uv(p, n)
            albedo = np.zeros((len(p), 3))
            for k, tex in enumerate(self.prints):
                sel = face == k
                if sel.any():
                    s = tex.shape[0]
                    albedo[sel] = sample_bilinear(tex, u[sel] * (s - 1), v[sel] * (s - 1), cv2.BORDER_REFLECT_101)
            lambert = np.clip(n @ LIGHT_DIR, 0.0, 1.0)
            color[on_box] = albedo * (0.45 + 0.55 * lambert)[:, None]
        depth = np.where(geom[n_aa:] == self.box_id, t[n_aa:], np.inf).reshape(H, W).astype(np.float32)
        return color.reshape(4, H, W, 3), on_box.reshape(4, H, W), depth


def _ring(count: int, elevation_deg: float, distance: float, phase_deg: float, rng) -> list[tuple[float, float, float]]:
    out = []
    for k in range(count):
        az = np.radians(phase_deg + 360.0 * k / count + rng.uniform(-3, 3))
        el = np.radians(elevation_deg + rng.uniform(-3, 3))
        d = distance * rng.uniform(0.95, 1.05)
        out.append((az, el, d))
    return out


def _camera(az: float, el: float, dist: float, K, width: int, height: int, name: str) -> Camera:
    eye = TARGET + dist * np.array([np.cos(el) * np.sin(az), -np.cos(el) * np.cos(az), np.sin(el)])
    R = look_at(eye, TARGET, np.array([0.0, 0.0, 1.0]))
    return Camera(K, R, -R @ eye, width, height, name)


def generate_object(out, views: int = 36, novel: int = 6, width: int = 480, height: int = 360, seed: int = 0, alpha: bool = False) -> Path:
    """Write the object capture to `out`: `views` photos on two rings (elevation about 25
    and 50 deg, 5/9 and 4/9 of them), shuffled names, and `novel` test views between the
    rings. alpha: the photos and novel views as RGBA cut-outs of the box. Deterministic for a seed."""
    if views < 6:
        raise ValueError("views must be >= 6")
    out = Path(out)
    rng = np.random.default_rng(seed)
    renderer = ObjectRenderer(_prints(rng))
    K = intrinsics(0.9 * width, 0.9 * width, width / 2, height / 2)
    low = views * 5 // 9
    poses = _ring(low, 25.0, 1.3, 0.0, rng) + _ring(views - low, 50.0, 1.25, 180.0 / (views - low), rng)
    names = [f"IMG_{n:04d}.png" for n in rng.choice(10_000, size=views, replace=False)]
    train = [_camera(*pose, K, width, height, name) for pose, name in zip(poses, names)]
    test = [
        _camera(np.radians(360.0 * (k + 0.5) / max(novel, 1) + 7.0), np.radians(37.0), 1.28, K, width, height, f"novel_{k:03d}.png")
        for k in range(novel)
    ]
    for folder, cams, depth_dir in ((out, train, out / "depth"), (out / "novel", test, None)):
        if not cams:
            continue
        (folder / "images").mkdir(parents=True, exist_ok=True)
        if depth_dir is not None:
            depth_dir.mkdir(parents=True, exist_ok=True)
        doc = {}
        for cam in cams:
            if alpha:
                rgba, depth = renderer.render_rgba(cam)
                cv2.imwrite(str(folder / "images" / cam.name), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
            else:
                rgb, depth = renderer.render(cam)
                cv2.imwrite(str(folder / "images" / cam.name), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if depth_dir is not None:
                np.save(depth_dir / (Path(cam.name).stem + ".npy"), depth)
            d = cam.to_json()
            d.pop("name")
            doc[cam.name] = d
        (folder / "ground_truth_cameras.json").write_text(json.dumps(doc, indent=1))
    import_open3d().io.write_triangle_mesh(str(out / "scene_mesh.ply"), renderer.meshes)
    return out
