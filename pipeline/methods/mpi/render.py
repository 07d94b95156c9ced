"""Rendering multiplane images: one pass over tiles of target pixels samples each plane
through its homography (bilinear, premultiplied RGBA in uint8) and composites front to
back until a pixel is opaque, which also gives the coverage and the expected depth. A
plane is skipped for a whole tile where the tile's footprint on it (the hull of its
corners' images) holds no alpha, looked up in a summed-area table of the plane's occupied
blocks. With several MPIs the nearest two (pipeline.render.view_costs) are rendered and
blended per pixel: each by its inverse cost times its confidence there (how surely its
reference saw the surfaces the pixel shows and how well the MPI reproduced its training
views there, Mpi.confidence: the planes' confidences composited as their colours are,
over the pixel's coverage, so that the weight changes as smoothly as the image across an
outline), so that where one MPI shows what its reference could not see (behind a
foreground edge, beyond its frame) or fits badly, the other's view of it wins; where
neither is sure, the third nearest joins the blend there.

Two kernels draw the same images: the C++ one of pipeline.methods.mpi.render_cpp
(vectorized over pixels; used where it builds) and the numba one here (the fallback and
the reference).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from ... import native
from ...geometry.camera import Camera
from ...render import BACKGROUND, RenderResult, view_costs
from .planes import Mpi

BLOCK = 4  # plane pixels per side of an occupancy block
TILE = 16  # target pixels per side of a tile (the numba kernel's)
T_MIN = 1e-3  # a pixel stops compositing where its transmittance falls below this (both kernels)
CONF_FLOOR = 1e-3  # added to a pixel's confidence: no MPI's weight is 0 (both kernels)
KERNELS = native.KERNELS


@njit(cache=True, parallel=True)
def occupancy_tables(planes):
    """(D, GH + 1, GW + 1) int32 summed-area tables over each plane's BLOCK x BLOCK pixel
    blocks of whether the block holds any alpha > 0: a rectangle of blocks is empty where
    its sum is 0."""
    block = BLOCK
    D, PH, PW, _ = planes.shape
    GH = (PH + block - 1) // block
    GW = (PW + block - 1) // block
    sat = np.zeros((D, GH + 1, GW + 1), np.int32)
    for i in prange(D):
        for by in range(GH):
            row = 0
            for bx in range(GW):
                occ = 0
                for y in range(by * block, min(PH, (by + 1) * block)):
                    for x in range(bx * block, min(PW, (bx + 1) * block)):
                        if planes[i, y, x, 3] > 0:
                            occ = 1
                            break
                    if occ:
                        break
                row += occ
                sat[i, by + 1, bx + 1] = sat[i, by, bx + 1] + row
    return sat


@njit(cache=True)
def bilinear_tap(image, x0, y0, fx, fy):
    """(PH, PW) `image` interpolated at (x0 + fx, y0 + fy) in pixel-index coordinates,
    zero outside it."""
    PH, PW = image.shape
    s = 0.0
    for dy in range(2):
        yy = y0 + dy
        if yy < 0 or yy >= PH:
            continue
        wy = fy if dy == 1 else 1.0 - fy
        for dx in range(2):
            xx = x0 + dx
            if xx >= 0 and xx < PW:
                s += wy * (fx if dx == 1 else 1.0 - fx) * image[yy, xx]
    return s


@njit(cache=True, parallel=True, fastmath=True)
def render_planes(planes, occupancy, homographies, num, den_coeffs, confidence, use_confidence, gate, use_gate, weight,
                  rgb, cover, depth, wsum, surest, use_surest):
    """Warp and composite, front to back, per TILE x TILE tile of target pixels, stopping
    where a pixel is opaque and skipping a plane where the tile sees none of its alpha.

    planes (D, PH, PW, 4) uint8 premultiplied RGBA, nearest first; occupancy (D, GH + 1,
    GW + 1) their occupancy_tables; homographies (D, 3, 3) take target pixels to plane
    pixels (COLMAP convention, centres at +0.5); plane i's z-depth at target pixel (u, v)
    is num[i] / (den_coeffs . (u, v, 1)). Adds the composite to the accumulators, weighted
    by `weight` (where use_confidence, times CONF_FLOOR plus the planes' confidence (D,
    PH, PW) uint8 averaged by their weights in the pixel's composite; where use_gate,
    times the pixel of `gate` (H, W), and pixels whose gate is 0 are not drawn): rgb (H, W,
    3) the premultiplied colour, cover (H, W) the coverage, depth (H, W) coverage times the
    expected depth and wsum (H, W) the weights (finish_composite turns them into an
    image); where use_surest, surest (H, W) keeps each drawn pixel's largest confidence
    (plus CONF_FLOOR; 1 without confidence).
    Sampling is bilinear with transparent black outside the planes; the skipping changes
    no pixel."""
    D, PH, PW, _ = planes.shape
    H, W = cover.shape
    GH = occupancy.shape[1] - 1
    GW = occupancy.shape[2] - 1
    ntx = (W + TILE - 1) // TILE
    nty = (H + TILE - 1) // TILE
    for tile in prange(ntx * nty):
        ty = tile // ntx
        tx = tile - ty * ntx
        xa = tx * TILE
        ya = ty * TILE
        xb = min(W, xa + TILE)
        yb = min(H, ya + TILE)
        tw = xb - xa
        n = tw * (yb - ya)
        T = np.ones(n)
        R = np.zeros(n)
        G = np.zeros(n)
        Bl = np.zeros(n)
        Z = np.zeros(n)
        Cf = np.zeros(n)
        active = n
        if use_gate:  # pixels the gate closes start (and stay) finished
            for k in range(n):
                if not gate[ya + k // tw, xa + k - (k // tw) * tw] > 0.0:
                    T[k] = 0.0
                    active -= 1
            if active == 0:
                continue
        for i in range(D):
            if active == 0:
                break
            h = homographies[i]
            # the tile's corners on the plane: where all lie in front, the tile's image is
            # their convex hull, and planes without alpha there are skipped
            inside = True
            mnx = 1e30
            mny = 1e30
            mxx = -1e30
            mxy = -1e30
            for c in range(4):
                u = float(xa if c % 2 == 0 else xb)
                v = float(ya if c < 2 else yb)
                pz = h[2, 0] * u + h[2, 1] * v + h[2, 2]
                if pz <= 0.0:
                    inside = False
                    break
                px = (h[0, 0] * u + h[0, 1] * v + h[0, 2]) / pz - 0.5
                py = (h[1, 0] * u + h[1, 1] * v + h[1, 2]) / pz - 0.5
                mnx = min(mnx, px)
                mny = min(mny, py)
                mxx = max(mxx, px)
                mxy = max(mxy, py)
            if inside:
                if mxx <= -1.0 or mxy <= -1.0 or mnx >= PW or mny >= PH:
                    continue
                bx0 = max(0, int(np.floor(mnx)) // BLOCK)
                by0 = max(0, int(np.floor(mny)) // BLOCK)
                bx1 = min(GW, (int(np.floor(mxx)) + 1) // BLOCK + 1)
                by1 = min(GH, (int(np.floor(mxy)) + 1) // BLOCK + 1)
                if bx1 <= bx0 or by1 <= by0:
                    continue
                if occupancy[i, by1, bx1] - occupancy[i, by0, bx1] - occupancy[i, by1, bx0] + occupancy[i, by0, bx0] == 0:
                    continue
            h00 = h[0, 0]
            h10 = h[1, 0]
            h20 = h[2, 0]
            for yy_ in range(yb - ya):
                v = ya + yy_ + 0.5
                u = xa + 0.5
                # the homography's rows at the row's first pixel, stepped by column
                qx = h00 * u + h[0, 1] * v + h[0, 2]
                qy = h10 * u + h[1, 1] * v + h[1, 2]
                qz = h20 * u + h[2, 1] * v + h[2, 2]
                for xx_ in range(tw):
                    k = yy_ * tw + xx_
                    ex = qx
                    ey = qy
                    ez = qz
                    qx += h00
                    qy += h10
                    qz += h20
                    t = T[k]
                    if t < T_MIN or ez <= 0.0:
                        continue
                    inv = 1.0 / ez
                    px = ex * inv - 0.5
                    py = ey * inv - 0.5
                    if px <= -1.0 or py <= -1.0 or px >= PW or py >= PH:
                        continue
                    x0 = int(np.floor(px))
                    y0 = int(np.floor(py))
                    fx = px - x0
                    fy = py - y0
                    w00 = (1.0 - fx) * (1.0 - fy)
                    w01 = fx * (1.0 - fy)
                    w10 = (1.0 - fx) * fy
                    w11 = fx * fy
                    inner = x0 >= 0 and y0 >= 0 and x0 + 1 < PW and y0 + 1 < PH
                    if inner:
                        s3 = (w00 * planes[i, y0, x0, 3] + w01 * planes[i, y0, x0 + 1, 3]
                              + w10 * planes[i, y0 + 1, x0, 3] + w11 * planes[i, y0 + 1, x0 + 1, 3])
                        if s3 <= 0.0:
                            continue
                        s0 = (w00 * planes[i, y0, x0, 0] + w01 * planes[i, y0, x0 + 1, 0]
                              + w10 * planes[i, y0 + 1, x0, 0] + w11 * planes[i, y0 + 1, x0 + 1, 0])
                        s1 = (w00 * planes[i, y0, x0, 1] + w01 * planes[i, y0, x0 + 1, 1]
                              + w10 * planes[i, y0 + 1, x0, 1] + w11 * planes[i, y0 + 1, x0 + 1, 1])
                        s2 = (w00 * planes[i, y0, x0, 2] + w01 * planes[i, y0, x0 + 1, 2]
                              + w10 * planes[i, y0 + 1, x0, 2] + w11 * planes[i, y0 + 1, x0 + 1, 2])
                    else:  # at the plane's edge: the taps outside it are transparent black
                        s0 = bilinear_tap(planes[i, :, :, 0], x0, y0, fx, fy)
                        s1 = bilinear_tap(planes[i, :, :, 1], x0, y0, fx, fy)
                        s2 = bilinear_tap(planes[i, :, :, 2], x0, y0, fx, fy)
                        s3 = bilinear_tap(planes[i, :, :, 3], x0, y0, fx, fy)
                    a = s3 * (1.0 / 255.0)
                    if a <= 0.0:
                        continue
                    ts = t * (1.0 / 255.0)
                    R[k] += ts * s0
                    G[k] += ts * s1
                    Bl[k] += ts * s2
                    Z[k] += t * a * num[i]
                    if use_confidence:  # weighted as the plane's colour is, from the same taps
                        if inner:
                            c = (w00 * confidence[i, y0, x0] + w01 * confidence[i, y0, x0 + 1]
                                 + w10 * confidence[i, y0 + 1, x0] + w11 * confidence[i, y0 + 1, x0 + 1])
                        else:
                            c = bilinear_tap(confidence[i], x0, y0, fx, fy)
                        Cf[k] += t * a * c * (1.0 / 255.0)
                    t *= 1.0 - a
                    T[k] = t
                    if t < T_MIN:
                        active -= 1
        for k in range(n):
            y = ya + k // tw
            x = xa + k - (k // tw) * tw
            if use_gate and not gate[y, x] > 0.0:
                continue
            c = 1.0 - T[k]
            conf = (Cf[k] / c if c > 1e-6 else 0.0) + CONF_FLOOR if use_confidence else 1.0
            wk = weight * conf
            if use_gate:
                wk *= gate[y, x]
            if use_surest:
                surest[y, x] = max(surest[y, x], conf)
            rgb[y, x, 0] += wk * R[k]
            rgb[y, x, 1] += wk * G[k]
            rgb[y, x, 2] += wk * Bl[k]
            cover[y, x] += wk * c
            wsum[y, x] += wk
            den = den_coeffs[0] * (x + 0.5) + den_coeffs[1] * (y + 0.5) + den_coeffs[2]
            if c > 1e-6 and den > 0:
                depth[y, x] += wk * Z[k] / den


@njit(cache=True, fastmath=True)
def finish_composite(rgb, cover, depth, wsum, background):
    """In place: the accumulated premultiplied colour and coverage divided by the
    accumulated weights, the colour over `background` (3,) float32, clipped to [0, 1];
    coverage clipped to [0, 1]; depth divided by the coverage (0 where empty). In float32,
    the accumulators' type, which is faster than float64 here."""
    H, W = cover.shape
    one = np.float32(1.0)
    zero = np.float32(0.0)
    for y in range(H):
        for x in range(W):
            s = wsum[y, x]
            inv = one / s if s > zero else zero
            c = cover[y, x] * inv
            for ch in range(3):
                rgb[y, x, ch] = min(max(rgb[y, x, ch] * inv + (one - c) * background[ch], zero), one)
            depth[y, x] = depth[y, x] * inv / c if c > np.float32(1e-6) else zero
            cover[y, x] = min(max(c, zero), one)


def render_kernel(name: str = "auto"):
    """Which plane kernel draws: `cpp` (pipeline.methods.mpi.render_cpp, built on first
    use), `numba` (render_planes here), or `auto` (`$IBR_MPI_KERNELS`, else the C++ one
    where it builds)."""
    from . import render_cpp

    return native.choose_kernel(name, "IBR_MPI_KERNELS", render_cpp.available, "the C++ MPI kernel")


class _Planes:
    """One MPI as the chosen kernel reads it: its grid, texels and occupancy tables (only
    the kernel's copy of the planes is kept: the C++ kernel's bordered texels, or the
    planes themselves for numba)."""

    def __init__(self, mpi: Mpi, kernel: str, occupancy: np.ndarray | None = None):
        from . import render_cpp

        self.grid = mpi.grid
        self.kernel = kernel
        self.occupancy = occupancy_tables(mpi.planes) if occupancy is None else occupancy
        self.texels = render_cpp.packed_texels(mpi.planes) if kernel == "cpp" else mpi.planes
        conf = mpi.confidence
        if kernel == "cpp":
            self.confidence = None if conf is None else render_cpp.packed_confidence(conf)
        else:
            self.confidence = np.zeros((1, 1, 1), np.uint8) if conf is None else np.ascontiguousarray(conf, np.uint8)
        self.use_confidence = conf is not None

    def draw(self, target: Camera, weight: float, rgb, cover, depth, wsum, gate: np.ndarray | None = None,
             surest: np.ndarray | None = None) -> None:
        """Add this MPI's composite seen from `target`, weighted by `weight` (times its
        confidence there where it has one, and times `gate` (H, W) float32 where given),
        to the accumulators; `surest` (H, W) float32, where given, keeps each pixel's
        largest confidence drawn."""
        from . import render_cpp

        num, den_coeffs = self.grid.depth_in(target)
        homographies = self.grid.homographies(target)
        if self.kernel == "cpp":
            render_cpp.render_planes(self.texels, self.occupancy, BLOCK, homographies, num, den_coeffs, self.confidence,
                                     gate, weight, rgb, cover, depth, wsum, surest)
        else:
            unused = np.ones((1, 1), np.float32)
            render_planes(self.texels, self.occupancy, homographies, num, den_coeffs, self.confidence, self.use_confidence,
                          unused if gate is None else gate, gate is not None, weight, rgb, cover, depth, wsum,
                          unused if surest is None else surest, surest is not None)


def _accumulators(target: Camera) -> tuple[np.ndarray, ...]:
    """Zeroed rgb (H, W, 3), cover, depth and wsum (H, W) float32 for _Planes.draw."""
    H, W = target.height, target.width
    return (np.zeros((H, W, 3), np.float32), *(np.zeros((H, W), np.float32) for _ in range(3)))


def _finish(acc: tuple[np.ndarray, ...], background) -> RenderResult:
    """The accumulated composites as an image over `background` (3,)."""
    rgb, cover, depth, wsum = acc
    finish_composite(rgb, cover, depth, wsum, np.asarray(background, np.float32))
    return RenderResult(rgb, cover, depth)


def render_mpi(mpi: Mpi, target: Camera, background: np.ndarray, occupancy: np.ndarray | None = None, kernels: str = "auto") -> RenderResult:
    """One MPI seen from `target`: colour over `background` (3,), coverage, expected depth.
    occupancy: occupancy_tables(mpi.planes), computed here where not given. kernels: see
    render_kernel."""
    acc = _accumulators(target)
    _Planes(mpi, render_kernel(kernels), occupancy).draw(target, 1.0, *acc)
    return _finish(acc, background)


# Where even the surer of the blended MPIs has a pixel's confidence below UNSURE_HI, the
# next nearest MPI joins the blend there: with its full weight below UNSURE_LO, ramped to
# none at UNSURE_HI (no seam). A third reference often saw what neither of the two nearest
# did (behind an edge, beyond their frames); drawn only there (the kernels skip the
# pixels whose gate is 0), it costs a fraction of a third MPI everywhere. Near one
# reference, whose MPI then all but reproduces its photo, a farther MPI only blurs what
# that one fits less well: the next one's weight is also ramped from none where its
# inverse view cost is NEXT_LO of the nearest's to full at NEXT_HI, so it fades in and out
# along a path (BENCHMARKS.md, "Multiplane images on a forward-facing capture").
UNSURE_LO, UNSURE_HI = 0.2, 0.5
NEXT_LO, NEXT_HI = 0.1, 0.3
# a block of GATE_BLOCK x GATE_BLOCK pixels (the C++ kernel's tile) with fewer open pixels
# is closed: the kernel spends about as much on one open pixel of a tile as on all
GATE_BLOCK, GATE_MIN_OPEN = 8, 8


@njit(cache=True)
def unsure_gate(surest, scale, gate):
    """Into gate (H, W) float32: scale times the ramp from 1 where surest (H, W), the
    largest confidence of the blended MPIs, is below UNSURE_LO to 0 at UNSURE_HI, closed in
    the blocks with fewer than GATE_MIN_OPEN open pixels. Returns how many pixels are open."""
    H, W = surest.shape
    total = 0
    for by in range(0, H, GATE_BLOCK):
        for bx in range(0, W, GATE_BLOCK):
            n = 0
            for y in range(by, min(H, by + GATE_BLOCK)):
                for x in range(bx, min(W, bx + GATE_BLOCK)):
                    g = min(max((UNSURE_HI - surest[y, x]) / (UNSURE_HI - UNSURE_LO), 0.0), 1.0) * scale
                    gate[y, x] = g
                    n += g > 0.0
            if n < GATE_MIN_OPEN:
                gate[by : min(H, by + GATE_BLOCK), bx : min(W, bx + GATE_BLOCK)] = 0.0
            else:
                total += n
    return total


class MpiRenderer:
    """The nearest `blend` MPIs of the target, blended per pixel by inverse view cost
    times confidence, and with `backup` the next nearest where they are unsure (UNSURE_LO,
    UNSURE_HI) and the target is not at one reference (NEXT_LO, NEXT_HI). radius: the
    scene radius (scene units) that scales camera distances in view_costs. kernels: see
    render_kernel."""

    def __init__(self, mpis: list[Mpi], radius: float, blend: int = 2, background=BACKGROUND, kernels: str = "auto",
                 backup: bool = True):
        kernel = render_kernel(kernels)
        self.planes = [_Planes(m, kernel) for m in mpis]
        self.radius = radius
        self.blend = blend
        self.backup = backup
        self.background = np.asarray(background, np.float32)

    def render(self, camera: Camera) -> RenderResult:
        costs = view_costs([p.grid.camera for p in self.planes], camera, self.radius)
        order = np.argsort(costs)[: self.blend + int(self.backup)]
        w = 1.0 / np.maximum(costs[order], 1e-6)
        w = w / w.sum()
        near = np.clip((w[-1] / w[0] - NEXT_LO) / (NEXT_HI - NEXT_LO), 0.0, 1.0) if len(order) > self.blend else 0.0
        acc = _accumulators(camera)
        # per pixel, the largest confidence of the blended MPIs: kept only where the next may join
        surest = np.zeros_like(acc[3]) if near > 0 else None
        for i, wi in zip(order[: self.blend], w):
            self.planes[i].draw(camera, float(wi), *acc, surest=surest)
        if near > 0:
            gate = np.empty_like(surest)
            if unsure_gate(surest, np.float32(near), gate):
                self.planes[order[-1]].draw(camera, float(w[-1]), *acc, gate=gate)
        return _finish(acc, self.background)
