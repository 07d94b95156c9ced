"""Rendering layered depth images by forward splatting (Shade et al. 1998).

For a novel camera, the two reference LDIs nearest it (pipeline.render.view_costs), and up
to BLEND_REFERENCES in all where the next are about as near (FARTHER_COST_RATIO), are
warped: every layer sample is unprojected from its reference pixel and projected into the
novel camera, then splatted as a square whose side is the sample's footprint (the
reference pixel scaled by the focal-length and depth ratios, at least 1 px) into a
z-buffer, so the nearest surface wins; the samples of that surface that reach a pixel
blend there, weighted by their distance to it, so the surface stays where its samples are
(splat). A pixel of a warp whose neighbours are nearer nearly all round is a crack in
their surface (samples spread wider than their squares, at a limb seen more frontally than
from the reference) and takes that surface (close_cracks). The references, each weighted
by its inverse view cost, vote at every pixel for the surface they show (vote_surfaces): a
reference's surface gathers the weights of the references that observe a depth within
DEPTH_AGREE of it, the surface with the most wins (the nearer reference's on a tie: where
two disagree, the nearer one's stays), and the colours of every reference at that depth
blend by weight: each reference's samples sit a little apart from the others' (its own
depth errors), and the mean of several keeps the texture where the photos have it.
Surfaces the ldi stage inferred (support 0, filled where no depth sample landed) do not
vote. Every reference is built from all the views' depth samples in its frame, so a
reference that disagrees with the others shows its own resampling error: a foreground edge
fattened by its larger splats, seen more obliquely, or a surface it sees at a grazing
angle, thinly, with samples of the surface beside it behind. One reference's error does
not repeat in the others, so the surface most of the weight agrees on is the one to show.
The references' front layers are warped and blended first, and their layers behind the
front (warped and blended the same way) show only where no front reaches the pixel: a
disocclusion. Where a reference's front layer misses a surface it sees (its samples thin
out at the outlines of objects), its layers behind would otherwise show through there in
front of the other references' fronts. Nor do they show where a front at their depth lies
a few pixels away (gaps_in_fronts): that gap is the front surface's own (its samples
landed apart: a thin strip whose depth the reference got wrong), and the hole fill
continues the front, whose colours are the reference photo's, where the layer behind holds
the other views' samples. While more than 1 % of the frame is still empty, the next
references in order fill what they can of it (only that). Small holes left over are filled
from the farthest (background) valid neighbour, repeatedly, never from the foreground;
what stays empty gets the background colour and alpha 0.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numba import njit, prange

from ...geometry.camera import Camera
from ...render import BACKGROUND, RenderResult, view_costs
from .layer_arrays import layer_pixels

DEPTH_AGREE = 0.03  # relative depth within which two references show the same surface
FILL_PASSES = 6  # hole filling: each pass fills holes with a valid 8-neighbour
BLEND_DEPTH = 0.02  # relative depth behind a pixel's nearest sample within which samples blend there
CRACK_GAP = 0.05  # relative depth by which a crack's neighbours are nearer than it
CRACK_NEIGHBOURS = 6  # of the 8 neighbours, at least this many nearer make a pixel a crack
GAP_RADIUS = 4  # pixels within which a front at a layer behind's depth makes its pixel a gap in that front
GAP_DEPTH = 0.1  # relative depth within which that front is at the layer behind's depth
FALLBACK_MIN_EMPTY = 0.01  # farther references are warped while this share of the frame is empty
BLEND_REFERENCES = 4  # at most this many of the nearest references are blended
# a reference beyond the two nearest joins the blend where the nearest one's view cost is
# at least the first share of its own, at full weight from the second: on a grid of views
# the four round a frame are about as near and each adds what it samples, but on a path a
# third reference lies twice as far as the two beside the frame and only blurs it
FARTHER_COST_RATIO = (0.55, 0.65)


@njit(cache=True)
def splat(u, v, z, size, color, width, height):
    """Z-buffered square splats, blended. u, v (N,) pixel coordinates, z (N,) depth,
    size (N,) side in pixels, color (N, 3). A sample covers every pixel its square
    overlaps; a pixel shows the samples within BLEND_DEPTH (relative) of its nearest,
    weighted by a tent around each sample's centre (one pass: a sample nearer than that
    starts the pixel afresh). Returns depth (H, W) of the nearest (inf = empty), rgb
    (H, W, 3), and the index of the nearest sample (H, W) int32 (-1 = empty)."""
    # The nearest sample alone would let every near sample's square overwrite its farther
    # neighbours' on a surface that recedes across the view, shifting the surface towards
    # its far side; weighting the samples of the front surface by their centres' distance
    # to the pixel centre keeps it in place (and antialiases).
    zbuf = np.full((height, width), np.inf, np.float32)
    acc = np.zeros((height, width, 3), np.float32)
    wsum = np.zeros((height, width), np.float32)
    shown = np.full((height, width), -1, np.int32)
    near = np.float32(1.0 / (1.0 + BLEND_DEPTH))
    for k in range(u.shape[0]):
        zk = z[k]
        if not zk > 0:
            continue
        uk, vk = u[k], v[k]
        h = np.float32(0.5) * size[k]
        r = np.float32(1.0) / (h + np.float32(0.5))
        x0 = max(0, int(np.floor(uk - h)))
        x1 = min(width, int(np.floor(uk + h)) + 1)
        y0 = max(0, int(np.floor(vk - h)))
        y1 = min(height, int(np.floor(vk + h)) + 1)
        c0, c1, c2 = color[k, 0], color[k, 1], color[k, 2]
        for y in range(y0, y1):
            wy = max(np.float32(1e-3), np.float32(1.0) - abs(np.float32(y) + np.float32(0.5) - vk) * r)
            for x in range(x0, x1):
                zp = zbuf[y, x]
                if zk * near > zp:
                    continue  # behind the surface shown here
                w = wy * max(np.float32(1e-3), np.float32(1.0) - abs(np.float32(x) + np.float32(0.5) - uk) * r)
                if zk < zp * near:  # in front of it: the pixel starts afresh
                    acc[y, x, 0] = w * c0
                    acc[y, x, 1] = w * c1
                    acc[y, x, 2] = w * c2
                    wsum[y, x] = w
                else:
                    acc[y, x, 0] += w * c0
                    acc[y, x, 1] += w * c1
                    acc[y, x, 2] += w * c2
                    wsum[y, x] += w
                if zk < zp:
                    zbuf[y, x] = zk
                    shown[y, x] = k
    for y in range(height):
        for x in range(width):
            s = wsum[y, x]
            if s > 0:
                s = np.float32(1.0) / s
                acc[y, x, 0] *= s
                acc[y, x, 1] *= s
                acc[y, x, 2] *= s
    return zbuf, acc, shown


@njit(cache=True, parallel=True)
def project_footprints(points, ref_depth, R, t, K, f_ratio):
    """Camera.project plus each sample's splat side, fused: points (N, 3) world, ref_depth
    (N,) z in the reference, R (3, 3), t (3,), K (3, 3) of the target, f_ratio its focal
    length over the reference's. Returns u, v, z, size (N,) float32; size 0 behind the
    camera, else the reference pixel's footprint, between 1 and 16 px, times 1.05."""
    n = points.shape[0]
    u = np.empty(n, np.float32)
    v = np.empty(n, np.float32)
    z = np.empty(n, np.float32)
    size = np.zeros(n, np.float32)
    for k in prange(n):
        x = R[0, 0] * points[k, 0] + R[0, 1] * points[k, 1] + R[0, 2] * points[k, 2] + t[0]
        y = R[1, 0] * points[k, 0] + R[1, 1] * points[k, 1] + R[1, 2] * points[k, 2] + t[1]
        zz = R[2, 0] * points[k, 0] + R[2, 1] * points[k, 1] + R[2, 2] * points[k, 2] + t[2]
        z[k] = zz
        if zz > 0:
            u[k] = K[0, 0] * x / zz + K[0, 1] * y / zz + K[0, 2]
            v[k] = K[1, 1] * y / zz + K[1, 2]
            size[k] = min(max(1.0, f_ratio * ref_depth[k] / zz), 16.0) * 1.05
        else:
            u[k] = 0.0
            v[k] = 0.0
    return u, v, z, size


@njit(cache=True)
def fill_holes(zbuf, rgb, passes):
    """Fill empty pixels (zbuf = inf) from their farthest valid 8-neighbour, `passes` times
    (each pass reads the image as the pass before left it); in place, and returned."""
    h, w = zbuf.shape
    ys, xs = np.nonzero(~np.isfinite(zbuf))
    n = ys.shape[0]
    src_y = np.empty(n, np.int64)
    src_x = np.empty(n, np.int64)
    for _ in range(passes):
        # the neighbour each still-empty pixel takes, all chosen before any is filled
        filled = 0
        for i in range(n):
            best = -1.0
            by, bx = -1, -1
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    yy, xx = ys[i] + dy, xs[i] + dx
                    if 0 <= yy < h and 0 <= xx < w and np.isfinite(zbuf[yy, xx]) and zbuf[yy, xx] > best:
                        best = zbuf[yy, xx]
                        by, bx = yy, xx
            src_y[i], src_x[i] = by, bx
            if by >= 0:
                filled += 1
        if filled == 0:
            break
        remaining = 0
        for i in range(n):
            if src_y[i] >= 0:
                zbuf[ys[i], xs[i]] = zbuf[src_y[i], src_x[i]]
                for c in range(3):
                    rgb[ys[i], xs[i], c] = rgb[src_y[i], src_x[i], c]
            else:
                ys[remaining], xs[remaining] = ys[i], xs[i]
                remaining += 1
        n = remaining
    return zbuf, rgb


@njit(cache=True, parallel=True)
def vote_surfaces(z, rgb, lay, inf, weights):
    """The warps of K references into one view as tuples of K arrays, nearest reference
    first, as LayeredDepthImage.warp returns them: z depth (H, W) (inf = empty), rgb
    (H, W, 3), lay layer index (H, W), inf (H, W) bool inferred; weighted by weights (K,)
    -> one composite (z, rgb, lay, inf) of the same shapes.

    At each pixel every reference's surface gathers the weights of the references that
    observe a depth within DEPTH_AGREE (relative) of its own; the observed surface with
    the largest sum wins, the nearer reference's on a tie, and the pixel takes its depth
    and the weighted mean colour of every reference at that depth (inferred ones too,
    which do not vote). Where no reference observes the pixel, the nearest one's inferred
    surface stays."""
    k = len(z)
    h, w = z[0].shape
    z_out = np.full((h, w), np.inf, np.float32)
    rgb_out = np.zeros((h, w, 3), np.float32)
    lay_out = np.full((h, w), -1, np.int32)
    inf_out = np.zeros((h, w), np.bool_)
    for y in prange(h):
        for x in range(w):
            cast = 0.0  # the weight of the references that observe the pixel
            for j in range(k):
                if np.isfinite(z[j][y, x]) and not inf[j][y, x]:
                    cast += weights[j]
            best, best_votes, best_observed = -1, -1.0, False
            for i in range(k):
                d = z[i][y, x]
                observed = not inf[i][y, x]
                if not np.isfinite(d) or (best_observed and not observed):
                    continue
                votes = 0.0
                for j in range(k):
                    if not inf[j][y, x] and abs(z[j][y, x] - d) <= DEPTH_AGREE * min(d, z[j][y, x]):
                        votes += weights[j]  # False for an empty (inf) warp
                if (observed and not best_observed) or votes > best_votes:
                    best, best_votes, best_observed = i, votes, observed
                if best_observed and best_votes >= cast:
                    break  # all the votes cast: no later surface has more
            if best < 0:
                continue
            d = z[best][y, x]
            total, r, g, b = 0.0, 0.0, 0.0, 0.0
            low = lay[best][y, x]
            for j in range(k):
                if abs(z[j][y, x] - d) <= DEPTH_AGREE * min(d, z[j][y, x]):
                    wj = max(weights[j], 1e-12)  # never 0: the winner itself is in the sum
                    total += wj
                    r += wj * rgb[j][y, x, 0]
                    g += wj * rgb[j][y, x, 1]
                    b += wj * rgb[j][y, x, 2]
                    low = min(low, lay[j][y, x])
            z_out[y, x] = d
            rgb_out[y, x, 0], rgb_out[y, x, 1], rgb_out[y, x, 2] = r / total, g / total, b / total
            lay_out[y, x] = low
            inf_out[y, x] = not best_observed
    return z_out, rgb_out, lay_out, inf_out


@njit(cache=True)
def gaps_in_fronts(zbuf, z_behind):
    """(H, W) bool: the pixels no front reaches (zbuf (H, W) inf) whose layer behind
    (z_behind (H, W), inf = none) lies within GAP_DEPTH (relative) of a front within
    GAP_RADIUS pixels: gaps in that front's surface rather than disocclusions."""
    h, w = zbuf.shape
    gap = np.zeros((h, w), np.bool_)
    for y in range(h):
        for x in range(w):
            d = z_behind[y, x]
            if np.isfinite(zbuf[y, x]) or not np.isfinite(d):
                continue
            tol = GAP_DEPTH * d
            for yy in range(max(0, y - GAP_RADIUS), min(h, y + GAP_RADIUS + 1)):
                for xx in range(max(0, x - GAP_RADIUS), min(w, x + GAP_RADIUS + 1)):
                    if abs(zbuf[yy, xx] - d) < tol:  # False for an empty (inf) front
                        gap[y, x] = True
                        break
                if gap[y, x]:
                    break
    return gap


@njit(cache=True)
def close_cracks(zbuf, rgb, shown):
    """Pixels of a warp that show a farther surface (or none) through a crack in a nearer
    one: at least CRACK_NEIGHBOURS of their 8 neighbours are nearer by more than CRACK_GAP
    (relative). Each takes the mean colour and depth of those neighbours and the nearest
    one's sample index, in place; zbuf (H, W) (inf = empty), rgb (H, W, 3), shown (H, W)."""
    h, w = zbuf.shape
    z0 = zbuf.copy()  # cracks are judged against the warp as splatted
    keep = np.float32(1.0 - CRACK_GAP)
    for y in range(1, h - 1):
        for x in range(1, w - 1):
            limit = z0[y, x] * keep
            n = 0
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    if z0[y + dy, x + dx] < limit:
                        n += 1
            if n < CRACK_NEIGHBOURS:
                continue
            sz = 0.0
            r = 0.0
            g = 0.0
            b = 0.0
            best = np.inf
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    zn = z0[y + dy, x + dx]
                    if zn < limit:
                        sz += zn
                        r += rgb[y + dy, x + dx, 0]
                        g += rgb[y + dy, x + dx, 1]
                        b += rgb[y + dy, x + dx, 2]
                        if zn < best:
                            best = zn
                            shown[y, x] = shown[y + dy, x + dx]
            zbuf[y, x] = sz / n
            rgb[y, x, 0] = r / n
            rgb[y, x, 1] = g / n
            rgb[y, x, 2] = b / n


class LayeredDepthImage:
    """One reference LDI: its camera and flat layer arrays (layer_arrays.py; color uint8)."""

    def __init__(self, camera: Camera, offsets, depth, color, max_layers: int | None = None, support=None):
        self.camera = camera
        pixel = layer_pixels(offsets)
        index = np.arange(len(depth)) - offsets[pixel]  # layer index within its pixel
        kept = np.nonzero(index < max_layers if max_layers else np.ones(len(depth), bool))[0]
        # the front samples first, then those behind: the renderer warps them apart
        kept = kept[np.argsort(index[kept] > 0, kind="stable")]
        self.front_count = int(np.sum(index[kept] == 0))
        y, x = np.divmod(pixel[kept], camera.width)
        uv = np.stack([x + 0.5, y + 0.5], axis=1)
        self.points = camera.unproject(uv, depth[kept].astype(np.float64))
        self.depth = depth[kept].astype(np.float64)
        self.color = color[kept].astype(np.float32) / 255.0
        self.layer = index[kept].astype(np.int32)
        # support 0: a front sample the ldi stage inferred where no depth sample landed
        self.inferred = (support[kept] == 0) if support is not None else np.zeros(len(kept), bool)
        self.nbytes = int(offsets.nbytes + depth.nbytes + color.nbytes)

    @property
    def has_layers_behind(self) -> bool:
        """Whether any pixel holds a layer behind its front (never with layers = 1)."""
        return self.front_count < len(self.depth)

    def warp(self, target: Camera, part: Literal["all", "front", "behind"] = "all"):
        """Warp the samples of `part` (every layer, the front layer, or the layers behind
        it) into `target` -> depth (H, W) (inf = empty), rgb (H, W, 3), layer index (H, W)
        (-1 = empty), inferred (H, W) bool (the pixel shows an inferred sample)."""
        s = {"all": slice(None), "front": slice(None, self.front_count), "behind": slice(self.front_count, None)}[part]
        f_ratio = float(np.sqrt(abs(np.linalg.det(target.K[:2, :2]) / np.linalg.det(self.camera.K[:2, :2]))))
        u, v, z, size = project_footprints(self.points[s], self.depth[s], target.R, target.t, target.K, f_ratio)
        zbuf, rgb, shown = splat(u, v, z, size, self.color[s], target.width, target.height)
        close_cracks(zbuf, rgb, shown)
        seen = shown >= 0
        layer = np.full(shown.shape, -1, np.int32)
        layer[seen] = self.layer[s][shown[seen]]
        inferred = np.zeros(shown.shape, bool)
        inferred[seen] = self.inferred[s][shown[seen]]
        return zbuf, rgb, layer, inferred


def references_to_blend(costs: np.ndarray, order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The references `order` (K,) ranked nearest first, with their view costs (K,) ->
    those blended (a prefix of order: the two nearest, and each farther one where the
    nearest's cost is at least FARTHER_COST_RATIO[0] of its own) and their weights, the
    inverse view cost, ramped in from that ratio to FARTHER_COST_RATIO[1]."""
    weights = 1.0 / np.maximum(costs, 1e-6)
    low, high = FARTHER_COST_RATIO
    ramp = np.clip((costs[0] / np.maximum(costs, 1e-12) - low) / (high - low), 0.0, 1.0)
    ramp[:2] = 1.0
    kept = int(np.argmin(np.append(ramp > 0, False)))  # the ramp falls with the cost: a prefix
    return order[:kept], (weights * ramp)[:kept]


class LdiRenderer:
    """Warps the reference LDIs nearest the target camera and composites them.
    radius: the scene radius (scene units) that scales camera distances in view_costs.
    blend: at most how many of the nearest references are composited by vote_surfaces
    (references_to_blend; 1: the nearest alone); farther ones then fill only what those
    leave empty."""

    def __init__(self, ldis: list[LayeredDepthImage], radius: float, blend: int = BLEND_REFERENCES, background=BACKGROUND):
        if blend < 1:
            raise ValueError(f"LdiRenderer blends at least the nearest reference, not {blend}")
        self.ldis = ldis
        self.radius = radius
        self.blend = blend
        self.background = np.asarray(background, np.float32)

    def render(self, camera: Camera) -> RenderResult:
        return self.render_with_layers(camera)[0]

    def render_without(self, camera: Camera, name: str | None) -> RenderResult:
        """The render without the reference LDI of the view called `name` (a leave-one-out
        check of how well the other references explain a training view)."""
        return self.render_with_layers(camera, without=name)[0]

    def render_with_layers(self, camera: Camera, without: str | None = None) -> tuple[RenderResult, np.ndarray]:
        """The render and the (H, W) int32 index of the layer each pixel shows (-1 where
        no layer reached it before hole filling; 0 is the front layer)."""
        costs = view_costs([l.camera for l in self.ldis], camera, self.radius)
        costs = np.where([l.camera.name == without for l in self.ldis], np.inf, costs)
        ranked = np.array([i for i in np.argsort(costs) if np.isfinite(costs[i])], np.int64)
        order = ranked[: self.blend]
        if len(order) == 0:
            empty = RenderResult(np.broadcast_to(self.background, (camera.height, camera.width, 3)).astype(np.float32),
                                 np.zeros((camera.height, camera.width), np.float32), np.zeros((camera.height, camera.width), np.float32))
            return empty, np.full((camera.height, camera.width), -1, np.int32)
        order, weights = references_to_blend(costs[order], order)
        zbuf, rgb, lay, _ = self._warp_blended(camera, order, "front", weights)
        if any(self.ldis[i].has_layers_behind for i in order) and not np.isfinite(zbuf).all():
            # the layers behind, where no front reaches the pixel and none continues there
            z_behind, rgb_behind, lay_behind, _ = self._warp_blended(camera, order, "behind", weights)
            z_behind[gaps_in_fronts(zbuf, z_behind)] = np.inf
            _fill_empty(zbuf, rgb, lay, z_behind, rgb_behind, lay_behind)
        for i in ranked[len(order):]:
            # what the nearest references do not see, a farther one may: it fills only that
            if np.mean(~np.isfinite(zbuf)) < FALLBACK_MIN_EMPTY:
                break
            _fill_empty(zbuf, rgb, lay, *self.ldis[i].warp(camera)[:3])
        covered = np.isfinite(zbuf)
        shown_layer = np.where(covered, lay, -1)
        zbuf, rgb = fill_holes(zbuf, rgb, FILL_PASSES)
        filled = np.isfinite(zbuf)
        rgb[~filled] = self.background
        depth = np.where(filled, zbuf, 0.0).astype(np.float32)
        return RenderResult(rgb.astype(np.float32), filled.astype(np.float32), depth), shown_layer

    def _warp_blended(self, camera: Camera, order, part: str, weights: np.ndarray):
        """The `part` of the references `order` warped into `camera` and composited by
        vote_surfaces, reference i weighted by weights[i]."""
        warps = [self.ldis[i].warp(camera, part) for i in order]
        return vote_surfaces(*(tuple(a) for a in zip(*warps)), np.asarray(weights, np.float64))


def _fill_empty(zbuf, rgb, lay, z_other, rgb_other, lay_other) -> None:
    """Where zbuf (H, W) is empty (inf) and z_other is not, take the other warp's depth,
    colour (H, W, 3) and layer index (H, W), in place."""
    take = ~np.isfinite(zbuf) & np.isfinite(z_other)
    rgb[take], zbuf[take], lay[take] = rgb_other[take], z_other[take], lay_other[take]
