"""path: the fly-through camera trajectory.

Kinds:
- ``interp`` (default): through the registered views in a sensible order (name order when
  the names follow the capture, as for video frames; else greedy nearest-neighbour order
  from an extreme view), smoothed over `smoothing` neighbours, with a C2 cubic position
  spline and a C2 rotation spline (scipy's RotationSpline) through up to `keyframes`
  keyframes, resampled to constant speed with eased ends. Views that share one position
  give a pan parameterized by rotation angle.
- ``orbit`` / ``ellipse`` / ``spiral``: around the scene centre, in the plane perpendicular
  to the up vector at the cameras' mean height; the ellipse's axes are fitted to the
  cameras (PCA), the spiral rises and falls.
- ``file``: a JSON of keyframes, either ours, ``{"keyframes": [{"camera_to_world": 4x4
  (OpenCV axes), "fov": vertical degrees}, ...]}``, or nerfstudio's camera path
  (``{"camera_path": [{"camera_to_world": 16 numbers, OpenGL axes, "fov"}, ...]}``), both
  in the SfM model's world frame.

Output: ``path.npz`` with c2w (F, 4, 4) float64 camera-to-world (OpenCV axes) and K
(F, 3, 3) float64, and ``path.json`` {frames, fps, width, height, kind, length}.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from ..core.cache import Artifact, sha256_file
from ..core.errors import InputError
from ..core.params import ParamError, Params, param
from ..core.stage import Stage, StageContext
from ..geometry.camera import OPENGL_FROM_OPENCV, Camera, intrinsics, look_at
from ..geometry.transforms import is_rotation
from .sfm import SceneFrame, read_sfm

PathKind = Literal["interp", "orbit", "ellipse", "spiral", "file"]


@dataclass(frozen=True)
class PathParams(Params):
    kind: PathKind = param("interp", "interp: a spline through the views; orbit, ellipse, spiral: around the scene centre; file: a keyframe JSON")
    duration: float = param(8.0, "seconds of video", gt=0)
    fps: float = param(30.0, "frames per second", gt=0)
    width: int = param(0, "output pixels; 0: from the photos, longest side capped at max_size (rounded down to even)", ge=0)
    height: int = param(0, "output pixels; 0 keeps the photos' aspect ratio", ge=0)
    max_size: int = param(960, "longest output side when width is 0", ge=0)
    keyframes: int = param(12, "interp: keyframes of the spline through the views", ge=2)
    smoothing: int = param(3, "interp: moving-average window (views) over positions and rotations", ge=1)
    ease: float = param(0.15, "share of the duration spent accelerating, and again decelerating", ge=0, lt=0.5)
    turns: float = param(1.0, "orbits / spirals per video", gt=0)
    file: str = param("", "keyframe JSON for kind = file (ours or nerfstudio's camera path)")

    def check(self) -> None:
        if self.kind == "file" and not self.file:
            raise ParamError("file", self.file, "path.kind = 'file' needs path.file = 'keyframes.json'")


MAX_FILE_DISTANCE = 1000.0  # keyframes farther from the scene centre than this many radii are refused


def fingerprint(source, params: PathParams, method=None):
    """The keyframe file's content decides the path."""
    if params.kind != "file":
        return None
    p = Path(params.file)
    if not p.is_file():
        raise InputError(f"path file {p} does not exist")
    return {"file_sha256": sha256_file(p)}


# -- ordering and smoothing ------------------------------------------------------------


def _path_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum()) if len(points) > 1 else 0.0


def order_views(cams: list[Camera]) -> list[int]:
    """Name order if it is a sensible path (at most 1.5x the nearest-neighbour tour),
    else the greedy nearest-neighbour order from the view farthest from the centroid."""
    centers = np.array([c.center for c in cams])
    by_name = sorted(range(len(cams)), key=lambda i: cams[i].name)
    start = int(np.argmax(np.linalg.norm(centers - centers.mean(0), axis=1)))
    order, left = [start], set(range(len(cams))) - {start}
    while left:
        last = centers[order[-1]]
        nxt = min(left, key=lambda i: np.linalg.norm(centers[i] - last))
        order.append(nxt)
        left.remove(nxt)
    nn_len = _path_length(centers[order])
    if _path_length(centers[by_name]) <= 1.5 * nn_len + 1e-12:
        return by_name
    return order


def _smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Moving average along axis 0 with edge padding; window <= 1 returns a copy."""
    if window <= 1 or len(values) < 3:
        return values.copy()
    pad = window // 2
    padded = np.concatenate([np.repeat(values[:1], pad, 0), values, np.repeat(values[-1:], pad, 0)])
    kernel = np.ones(window) / window
    return np.stack([np.convolve(padded[:, j], kernel, mode="valid")[: len(values)] for j in range(values.shape[1])], axis=1)


def _eased_samples(n: int, ease: float) -> np.ndarray:
    """(n,) arc-length fractions in [0, 1]: constant speed with eased (smooth) ends."""
    t = np.linspace(0.0, 1.0, n)
    if ease <= 0:
        return t
    # velocity: smooth ramp up over [0, ease], flat, ramp down over [1 - ease, 1]
    fine = np.linspace(0.0, 1.0, 4096)
    ramp = lambda x: np.clip(x, 0, 1) ** 2 * (3 - 2 * np.clip(x, 0, 1))  # noqa: E731
    vel = np.minimum(ramp(fine / ease), ramp((1 - fine) / ease))
    s = np.concatenate([[0.0], np.cumsum((vel[1:] + vel[:-1]) / 2 * np.diff(fine))])
    s /= s[-1]
    return np.interp(t, fine, s)


def interp_path(cams: list[Camera], frames: int, p: PathParams, keep_order: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3) positions and (F, 3, 3) world-to-camera rotations along the views
    (in `order_views` order, or as given with keep_order)."""
    from scipy.interpolate import CubicSpline
    from scipy.spatial.transform import Rotation, RotationSpline

    order = list(range(len(cams))) if keep_order else order_views(cams)
    centers = _smooth(np.array([cams[i].center for i in order]), p.smoothing)
    rots = Rotation.from_matrix(np.array([cams[i].R.T for i in order]))  # camera-to-world
    if p.smoothing > 1 and len(order) >= 3:
        q = rots.as_quat()
        q *= np.sign(np.sum(q * q[:1], axis=1, keepdims=True) + 1e-12)  # one hemisphere
        q = _smooth(q, p.smoothing)
        rots = Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True))
    n_key = min(len(order), max(2, p.keyframes))
    key_idx = np.unique(np.round(np.linspace(0, len(order) - 1, n_key)).astype(int))
    kc, kr = centers[key_idx], rots[key_idx]
    seg = np.linalg.norm(np.diff(kc, axis=0), axis=1)
    scale = np.linalg.norm(np.ptp(np.array([c.center for c in cams]), axis=0)) + 1e-12
    if seg.sum() < 1e-6 * max(scale, 1e-6) or np.any(seg < 1e-9 * max(seg.max(), 1e-12)):
        # coincident keyframes: parameterize by rotation angle (a pan) instead of distance
        seg = (kr[1:] * kr[:-1].inv()).magnitude()
        if seg.sum() < 1e-9:
            raise InputError("path: all views share one position and orientation; nothing to fly through")
        seg = np.maximum(seg, 1e-9 * seg.sum())
    knots = np.concatenate([[0.0], np.cumsum(seg)])
    pos_spline = CubicSpline(knots, kc, bc_type="natural") if len(knots) > 2 else None
    rot_spline = RotationSpline(knots, kr)
    # constant speed: arc length of the position spline (or of the knot parameter for pans)
    fine = np.linspace(0, knots[-1], 4000)
    if pos_spline is not None and np.linalg.norm(np.diff(kc, axis=0), axis=1).sum() > 1e-6 * max(scale, 1e-6):
        fp = pos_spline(fine)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fp, axis=0), axis=1))])
    else:
        arc = fine.copy()
    arc /= max(arc[-1], 1e-12)
    params = np.interp(_eased_samples(frames, p.ease), arc, fine)
    if pos_spline is not None:
        positions = pos_spline(params)
    else:
        positions = kc[0] + np.outer(params / knots[-1], kc[-1] - kc[0])
    R_c2w = rot_spline(params).as_matrix()
    return positions, np.transpose(R_c2w, (0, 2, 1))


def _frame_basis(scene: SceneFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    up = np.asarray(scene.up, float)
    a = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(up, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return up, e1, e2


def loop_path(cams: list[Camera], scene: SceneFrame, frames: int, p: PathParams) -> tuple[np.ndarray, np.ndarray]:
    """orbit / ellipse / spiral around the scene centre, looking at it."""
    center = np.asarray(scene.center, float)
    up, e1, e2 = _frame_basis(scene)
    rel = np.array([c.center for c in cams]) - center
    height = float(np.mean(rel @ up))
    flat = np.stack([rel @ e1, rel @ e2], axis=1)
    radius = float(np.median(np.linalg.norm(flat, axis=1)))
    if radius < 1e-6 * max(scene.radius, 1e-9):
        raise InputError(
            f"path.kind = {p.kind!r}: the cameras sit on the scene's vertical axis (orbit radius 0); "
            "use path.kind = 'interp' or a keyframe file"
        )
    ax1, ax2, r1, r2 = e1, e2, radius, radius
    if p.kind == "ellipse":
        cov = np.cov(flat.T) if len(flat) > 2 else np.eye(2)
        evals, evecs = np.linalg.eigh(cov)
        evals = np.maximum(evals, 1e-12)
        # axis ratio from the cameras' spread, capped at 2: a flatter ellipse passes so close
        # to the centre that the view direction whips round there
        ratio = min(float(np.sqrt(evals[1] / evals[0])), 2.0)
        r2, r1 = radius * ratio ** 0.5, radius / ratio ** 0.5  # geometric mean stays `radius`
        ax1 = evecs[0, 0] * e1 + evecs[1, 0] * e2
        ax2 = evecs[0, 1] * e1 + evecs[1, 1] * e2
    # start at the angle of the first camera (by name) so the video opens on a photographed view
    first = flat[min(range(len(cams)), key=lambda i: cams[i].name)]
    phase = float(np.arctan2(first[1], first[0]))
    # dense curve, then resampled to constant speed (an ellipse or spiral is not, in angle)
    u = np.linspace(0.0, 1.0, 8192)
    theta = phase + 2 * np.pi * p.turns * u
    heights = np.full_like(u, height)
    if p.kind == "spiral":
        heights = height + 0.25 * radius * np.sin(2 * np.pi * u * max(p.turns, 1.0))
    b1, b2 = (ax1, ax2) if p.kind == "ellipse" else (e1, e2)
    dense = center + np.outer(r1 * np.cos(theta), b1) + np.outer(r2 * np.sin(theta), b2) + np.outer(heights, up)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    arc /= arc[-1]
    s = _eased_samples(frames, p.ease)
    positions = np.stack([np.interp(s, arc, dense[:, j]) for j in range(3)], axis=1)
    rots = np.array([look_at(pos, center, up) for pos in positions])
    return positions, rots


def load_keyframes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) camera-to-world (OpenCV axes) and (N,) vertical fov in degrees."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"path file {path}: {e}") from None
    if isinstance(doc, dict) and "camera_path" in doc:
        entries, gl = doc["camera_path"], True
    elif isinstance(doc, dict) and "keyframes" in doc:
        entries, gl = doc["keyframes"], False
    else:
        raise InputError(f"path file {path}: expected a 'keyframes' list (or nerfstudio's 'camera_path')")
    if not isinstance(entries, list) or len(entries) < 2:
        raise InputError(f"path file {path}: needs at least 2 keyframes, found {len(entries) if isinstance(entries, list) else 0}")
    c2ws, fovs = [], []
    for i, e in enumerate(entries):
        try:
            m = np.asarray(e["camera_to_world"], float)
            fov = float(e.get("fov", 50.0))
        except (KeyError, TypeError, ValueError) as err:
            raise InputError(f"path file {path}: keyframe {i}: {err!r}") from None
        if m.size == 16:
            m = m.reshape(4, 4)
        elif m.size == 12:
            m = np.vstack([m.reshape(3, 4), [0, 0, 0, 1]])
        else:
            raise InputError(f"path file {path}: keyframe {i}: camera_to_world needs 12 or 16 numbers, found {m.size}")
        if not np.all(np.isfinite(m)):
            raise InputError(f"path file {path}: keyframe {i}: camera_to_world is not finite")
        if not is_rotation(m[:3, :3], tol=1e-3):
            raise InputError(f"path file {path}: keyframe {i}: the rotation part is not orthonormal (det {np.linalg.det(m[:3, :3]):.4f})")
        if not 1.0 <= fov < 179.0:
            raise InputError(f"path file {path}: keyframe {i}: fov {fov} is not in [1, 179) degrees")
        c2ws.append(m @ OPENGL_FROM_OPENCV if gl else m)
        fovs.append(fov)
    return np.array(c2ws), np.array(fovs)


def file_path(p: PathParams, frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c2w, fovs = load_keyframes(Path(p.file))
    key_cams = [Camera.from_camera_to_world(m, np.eye(3), 2, 2, f"{i:05d}") for i, m in enumerate(c2w)]
    sub = PathParams(kind="interp", keyframes=len(key_cams), smoothing=1, ease=p.ease)
    positions, rots = interp_path(key_cams, frames, sub, keep_order=True)
    t_key = np.linspace(0, 1, len(fovs))
    fov = np.interp(np.linspace(0, 1, frames), t_key, fovs)
    return positions, rots, fov


def output_size(cams: list[Camera], p: PathParams) -> tuple[int, int, float]:
    """(width, height, scale from the photos' median size to the output)."""
    ws = np.median([c.width for c in cams])
    hs = np.median([c.height for c in cams])
    if p.width > 0:
        w = p.width
        h = p.height if p.height > 0 else round(w * hs / ws)
    else:
        s = min(1.0, p.max_size / max(ws, hs)) if p.max_size > 0 else 1.0
        w, h = round(ws * s), round(hs * s)
    w, h = int(w) // 2 * 2, int(h) // 2 * 2
    if w < 2 or h < 2:
        raise InputError(f"path: output size {w}x{h} is too small")
    return w, h, w / ws


def run(ctx: StageContext) -> dict:
    p: PathParams = ctx.params
    sfm = read_sfm(ctx.inputs["sfm"])
    cams, scene = sfm.cameras, sfm.frame
    frames = max(2, int(round(p.duration * p.fps)))
    w, h, s = output_size(cams, p)
    fy = float(np.median([c.K[1, 1] for c in cams])) * h / np.median([c.height for c in cams])
    fovs = np.full(frames, np.degrees(2 * np.arctan(h / (2 * fy))))
    if p.kind == "interp":
        positions, rots = interp_path(cams, frames, p)
    elif p.kind == "file":
        positions, rots, fovs = file_path(p, frames)
        far = float(np.max(np.linalg.norm(positions - scene.center, axis=1)))
        if far > MAX_FILE_DISTANCE * scene.radius:
            raise InputError(
                f"path file {p.file}: a keyframe lies {far:.3g} scene units from the scene, {far / scene.radius:.0f} x its radius "
                f"(at most {MAX_FILE_DISTANCE:.0f} x); the keyframes must be in the SfM model's frame"
            )
    else:
        positions, rots = loop_path(cams, scene, frames, p)
    c2w = np.tile(np.eye(4), (frames, 1, 1))
    c2w[:, :3, :3] = np.transpose(rots, (0, 2, 1))
    c2w[:, :3, 3] = positions
    f = h / (2 * np.tan(np.radians(fovs) / 2))
    K = np.array([intrinsics(fi, fi, w / 2, h / 2) for fi in f])
    np.savez(ctx.out / "path.npz", c2w=c2w, K=K)
    length = _path_length(positions)
    doc = {"kind": p.kind, "frames": frames, "fps": p.fps, "width": w, "height": h, "length": length}
    (ctx.out / "path.json").write_text(json.dumps(doc, indent=1))
    return doc


def load_path(artifact: Artifact) -> tuple[list[Camera], dict]:
    """The path's cameras in frame order and its path.json."""
    doc = json.loads(artifact.file("path.json").read_text())
    data = np.load(artifact.file("path.npz"))
    cams = [
        Camera.from_camera_to_world(m, K, doc["width"], doc["height"], f"frame_{i:05d}")
        for i, (m, K) in enumerate(zip(data["c2w"], data["K"]))
    ]
    return cams, doc


STAGE = Stage(
    name="path",
    version="1",
    params=PathParams,
    needs=("sfm",),
    run=run,
    summary="fly-through trajectory: spline through the views, orbit, ellipse, spiral or a keyframe file",
    fingerprint=fingerprint,
)
