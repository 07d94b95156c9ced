"""Fitting a multiplane image to photos by gradient descent (torch on the CPU).

Parameters: per plane an RGB image and an alpha image as logits (D, 4, H, W) on the
PlaneGrid. A view is rendered by warping every plane into it with its homography
(grid_sample) and compositing front to back, C = sum_i c_i a_i prod_{j<i} (1 - a_j), the
background showing through what is left. The loss is (1 - l) L1 + l (1 - SSIM) against the
photo, plus priors on alpha: total variation (smooth layers, no speckle) and a sparsity
term that prefers each pixel's opacity on few planes (no fog of floaters). Part way
through, the faintest plane pixels are made transparent for good (prune), so that the
renderer finds empty space to skip. After the steps, a few least-squares sweeps over the
colours with the alphas held (solve_colours) fit what the short descent leaves of them:
the rendered colour is linear in the plane colours. The steps warp, composite and take
the priors in numba kernels with their gradients written out (warp.py, over.py,
priors.py): with torch ops each is a dozen passes over the stack, bound by memory, and
grid_sample's backward pass on the CPU is slow.

Initialisation is the plane sweep of the photos (Stereo Magnification's input volume): each
plane's colour is the mean of the photos warped onto it, and its alpha follows their
agreement (the variance across photos, a softmax over the planes). Where the surface the
reference view sees is known (its depth on the grid: the stage takes it from the fused mesh
or the multi-view stereo), it replaces the sweep in front (seed_surface): the planes before
it transparent, the two planes either side of it mostly opaque together (the stage's
surface_alpha, soft enough for the fit to clear it where the depth is wrong) with the
reference photo's colour; the planes behind keep the sweep, for the views that see past the
surface's edges. The surface's opacity is shared between the two planes in proportion to
its nearness to each in inverse depth, so that a surface between planes (a slanted floor)
is drawn at its own parallax in the other views, not at the nearest plane's, which shifts
each band of plane pixels by up to half a plane's parallax and tears the texture.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit, prange

from ...geometry.camera import Camera
from .planes import PlaneGrid
from .over import over
from .priors import alpha_priors
from .warp import warp


@dataclass(frozen=True)
class FitOptions:
    """How one MPI is fitted (the stage's MpiParams set iterations, lr, the lambdas,
    prune_alpha, the colour sweeps and their prior, and seed)."""

    iterations: int = 600
    """Adam steps after the plane-sweep initialisation (0: the initialisation alone)."""
    views_per_step: int = 1
    """Training views rendered per step, drawn without replacement."""
    lr: float = 0.05
    """Learning rate of the colour and alpha logits; decays exponentially to a tenth."""
    lambda_ssim: float = 0.2
    """Photometric loss (1 - l) L1 + l (1 - SSIM)."""
    lambda_tv: float = 0.01
    """Weight of the total variation of alpha on each plane."""
    lambda_sparsity: float = 0.002
    """Weight of mean a (1 - a): alphas pushed to 0 or 1."""
    init_temperature: float = 0.0003
    """Softmax temperature over the planes of the photos' colour variance (RGB in [0, 1])."""
    init_window: int = 5
    """The variance is box-averaged over this many plane pixels square before the softmax."""
    prune_alpha: float = 0.0
    """Plane pixels whose alpha is below this at `prune_at` of the steps are made
    transparent for good, and the remaining steps fit the rest without them (0: none;
    with no steps, the initialisation itself is pruned)."""
    prune_at: float = 2 / 3
    """The share of the steps after which the pruning happens."""
    colour_sweeps: int = 0
    """After the steps, this many least-squares sweeps over the plane colours with the
    alphas held (solve_colours)."""
    colour_prior: float = 4.0
    """Each sweep's pull towards the current colour, worth this many views (solve_colours)."""
    seed: int = 0
    """Random seed of the view order."""


@njit(cache=True, parallel=True)
def _plane_coordinates(H, gw, gh, h, w, out):
    """Fill out (D, h, w, 2) with _grid's coordinates, H (D, 3, 3) float64."""
    for i in prange(H.shape[0]):
        for y in range(h):
            v = y + 0.5
            for x in range(w):
                u = x + 0.5
                z = H[i, 2, 0] * u + H[i, 2, 1] * v + H[i, 2, 2]
                if z <= 0:  # behind the target: outside the plane, transparent
                    out[i, y, x, 0] = -2.0
                    out[i, y, x, 1] = -2.0
                    continue
                z = max(z, 1e-12)
                out[i, y, x, 0] = (H[i, 0, 0] * u + H[i, 0, 1] * v + H[i, 0, 2]) / z * (2.0 / gw) - 1.0
                out[i, y, x, 1] = (H[i, 1, 0] * u + H[i, 1, 1] * v + H[i, 1, 2]) / z * (2.0 / gh) - 1.0


def _grid(H: np.ndarray, grid: PlaneGrid, target: Camera) -> torch.Tensor:
    """(D, h, w, 2) grid_sample coordinates in the planes' images of the target pixels,
    from the (D, 3, 3) homographies `H` (PlaneGrid.homographies)."""
    out = np.empty((len(H), target.height, target.width, 2), np.float32)
    _plane_coordinates(np.ascontiguousarray(H, np.float64), float(grid.camera.width), float(grid.camera.height),
                       target.height, target.width, out)
    return torch.from_numpy(out)


def view_grids(grid: PlaneGrid, views: list[tuple[Camera, np.ndarray]]) -> list[torch.Tensor]:
    """Each view's (D, h, w, 2) _grid coordinates, which the fit's steps, its colour
    sweeps and plane_residuals all sample the planes at."""
    return [_grid(grid.homographies(cam), grid, cam) for cam, _ in views]


def composite(colour: torch.Tensor, alpha: torch.Tensor, background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Front-to-back over of D planes, nearest first: colour (D, 3, h, w) and alpha (D, h, w)
    in [0, 1]: (3, h, w) colour over `background` (3,), (h, w) coverage, (D, h, w) plane
    weights. The torch reference of over.over, the numba kernels the fit's steps use."""
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:1]), 1 - alpha[:-1]], 0), 0)
    w = alpha * trans
    cover = w.sum(0)
    rgb = (w[:, None] * colour).sum(0) + (1 - cover)[None] * background[:, None, None]
    return rgb, cover, w


class MpiModel(torch.nn.Module):
    """The logits of one MPI: colour (D, 3, H, W) and alpha (D, 1, H, W), apart so that
    the priors on alpha do not route gradients through the whole stack."""

    def __init__(self, grid: PlaneGrid, init_rgba: np.ndarray):
        super().__init__()
        self.grid = grid
        eps = 1e-4
        x = np.clip(init_rgba, eps, 1 - eps)
        logits = np.log(x / (1 - x)).astype(np.float32)
        self.colour = torch.nn.Parameter(torch.from_numpy(np.ascontiguousarray(logits[:, :3])))
        self.alpha = torch.nn.Parameter(torch.from_numpy(np.ascontiguousarray(logits[:, 3:])))

    def rgba(self) -> torch.Tensor:
        """(D, 4, H, W) in [0, 1], straight alpha."""
        return torch.cat([torch.sigmoid(self.colour), torch.sigmoid(self.alpha)], 1)

    def render(self, target: Camera, background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(3, h, w) colour and (h, w) coverage of the MPI seen from `target`."""
        g = _grid(self.grid.homographies(target), self.grid, target)
        rgb, cover, _ = composite(_warp(torch.sigmoid(self.colour), g), _warp(torch.sigmoid(self.alpha), g).squeeze(1), background)
        return rgb, cover


def _warp(planes: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """(D, C, H, W) planes sampled at (D, h, w, 2) grid_sample coordinates: (D, C, h, w)."""
    return F.grid_sample(planes, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def _onto_planes(grid: PlaneGrid, cam: Camera, img: np.ndarray, nearest: bool = False):
    """`img`, a (h, w, C) or (h, w) float32 image in `cam`, warped onto each plane in turn
    (nearest first; `nearest`: each plane pixel takes the nearest image pixel instead of
    interpolating, for values that must not blend, such as depths): yields (inside,
    warped), inside (H, W) uint8 (1 where the plane pixel is in the image) and warped
    (H, W, C) or (H, W) float32 (0 outside)."""
    import cv2

    W, H = grid.camera.width, grid.camera.height
    to_cv, from_cv = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]]), np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    ones = np.ones(img.shape[:2], np.uint8)
    # the homographies take photo pixels to plane pixels: warpPerspective's forward map
    for Hm in grid.homographies(cam):
        M = to_cv @ Hm @ from_cv
        # the border replicated so that edge pixels keep their value; outside, from a
        # nearest-neighbour warp of ones
        inside = cv2.warpPerspective(ones, M, (W, H), flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        flags = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        warped = cv2.warpPerspective(img, M, (W, H), flags=flags, borderMode=cv2.BORDER_REPLICATE)
        warped *= inside[..., None] if warped.ndim == 3 else inside
        yield inside, warped


def plane_residuals(model: MpiModel, views: list[tuple[Camera, np.ndarray]], background: np.ndarray,
                    grids: list[torch.Tensor] | None = None) -> np.ndarray:
    """(D, H, W) how badly the fitted MPI reproduces its own training views at each plane
    pixel: the views' absolute error (mean over RGB in [0, 1]) carried onto every plane and
    averaged over the views that see the plane pixel; NaN where none does. On the plane a
    pixel shows, this is the error of the views where they see that surface. grids: the
    views' view_grids where the caller has them."""
    bg = torch.from_numpy(np.asarray(background, np.float32))
    D = len(model.grid.depths)
    W, H = model.grid.camera.width, model.grid.camera.height
    total = np.zeros((D, H, W), np.float32)
    count = np.zeros((D, H, W), np.float32)
    with torch.no_grad():
        colour, alpha = torch.sigmoid(model.colour), torch.sigmoid(model.alpha).squeeze(1)
        if grids is None:
            grids = view_grids(model.grid, views)
        for (cam, img), g in zip(views, grids):
            # the fit's kernels: MpiModel.render's images, without its two grid_sample calls
            rgb = over(*warp(colour, alpha, g), bg)
            err = np.ascontiguousarray(np.abs(rgb.numpy().transpose(1, 2, 0) - img).mean(-1), np.float32)
            for i, (inside, warped) in enumerate(_onto_planes(model.grid, cam, err)):
                total[i] += warped
                count[i] += inside
    return np.where(count > 0, total / np.maximum(count, 1), np.nan).astype(np.float32)


def plane_sweep_init(grid: PlaneGrid, views: list[tuple[Camera, np.ndarray]], temperature: float, window: int = 5) -> np.ndarray:
    """(D, 4, H, W) initial RGBA: the mean of the photos warped onto each plane, and
    alphas whose front-to-back weights are a softmax over the planes of minus the photos'
    disagreement (colour variance) there. A plane pixel no photo sees takes the colour of
    the nearest one a photo sees on its plane."""
    import cv2

    D = len(grid.depths)
    W, H = grid.camera.width, grid.camera.height
    total = np.zeros((D, H, W, 3), np.float32)
    sq = np.zeros((D, H, W), np.float32)
    count = np.zeros((D, H, W), np.float32)
    for cam, img in views:
        for i, (inside, warped) in enumerate(_onto_planes(grid, cam, img)):
            total[i] += warped
            # three products summed: numpy's reduction over a last axis of length 3 is
            # several times slower
            sq[i] += warped[..., 0] * warped[..., 0] + warped[..., 1] * warped[..., 1] + warped[..., 2] * warped[..., 2]
            count[i] += inside
    mean = total
    seen = count > 0
    n = np.maximum(count, 1)
    mu = mean / n[..., None]
    var = np.where(seen, sq / n - (mu**2).sum(-1), 1.0)
    var = np.where(count >= 2, var, 1.0)  # a plane pixel seen once says nothing about depth
    if window > 1:  # agreement of a patch, not of one pixel (less noise in the winner)
        var = np.stack([cv2.blur(v, (window, window)) for v in var.astype(np.float32)])
    logit = -var / temperature
    logit -= logit.max(0, keepdims=True)
    wts = np.exp(logit)
    wts /= wts.sum(0, keepdims=True)
    # weights (front to back) -> over-compositing alphas
    alpha = np.zeros_like(wts)
    left = np.ones_like(wts[0])
    for i in range(D):
        alpha[i] = np.clip(wts[i] / np.maximum(left, 1e-6), 0, 1)
        left = left - wts[i]
    alpha[-1] = np.maximum(alpha[-1], 0.99)  # the farthest plane closes the stack
    return np.concatenate([_extend_seen(mu, seen).transpose(0, 3, 1, 2), alpha[:, None]], axis=1)


def depth_on_grid(grid: PlaneGrid, cam: Camera, depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 z-depth on the grid's pixels of the (h, w) z-depth map `depth` (0 =
    none) of a camera `cam` with the grid camera's pose (the reference view at another
    size), which the z-depth of both shares: the nearest map pixel, 0 outside its frame."""
    _, d = next(_onto_planes(grid, cam, depth.astype(np.float32), nearest=True))
    return d


def photo_on_grid(grid: PlaneGrid, cam: Camera, photo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (h, w, 3) `photo` of a camera `cam` with the grid camera's pose (the reference
    view at another size) on the grid's pixels: (H, W) bool where the photo sees the
    pixel, (H, W, 3) float32 its colour (0 outside)."""
    inside, colour = next(_onto_planes(grid, cam, photo.astype(np.float32)))
    return inside.astype(bool), colour


def seed_surface(rgba: np.ndarray, grid: PlaneGrid, depth: np.ndarray, seen: np.ndarray, photo: np.ndarray,
                 alpha: float) -> np.ndarray:
    """The initial (D, 4, H, W) straight RGBA `rgba` (plane_sweep_init's) with the reference's
    surface put in, in place: where depth (H, W), the z-depth of the surface on the grid's
    pixels (0 = none), is known, the planes in front of the surface get alpha 0 and the two
    planes either side of it together `alpha` of the pixel (front-to-back weights
    alpha (1 - f) and alpha f, f in [0, 1) the surface's position from the front plane to
    the back one in inverse depth; a surface nearer than the first plane or farther than
    the last takes that plane alone), with the colour of `photo` (H, W, 3), the reference
    photo on the grid's pixels (photo_on_grid), where it sees the pixel (`seen` (H, W)
    bool); the pad keeps the sweep's colour. Returns the (H, W) bool plane pixels that
    took a surface."""
    known = depth > 0
    inv = 1.0 / grid.depths  # decreasing: plane 0 is the nearest
    D = len(inv)
    s = 1.0 / np.where(known, depth, 1.0)
    # the front plane: the last one at or in front of the surface (the first, for a surface
    # in front of every plane); the back one behind it (the last plane has none: gap 0)
    front = np.clip(np.searchsorted(-inv, -s, side="right") - 1, 0, D - 1)
    back = np.minimum(front + 1, D - 1)
    gap = inv[front] - inv[back]
    # the clip puts a surface in front of the first plane on it (f < 0 there)
    f = np.clip((inv[front] - s) / np.where(gap > 0, gap, np.inf), 0.0, 1.0).astype(np.float32)
    a_front = alpha * (1.0 - f)
    # over-compositing: the back plane's alpha that leaves it the weight alpha f
    a_back = alpha * f / np.maximum(1.0 - a_front, 1e-6)
    planes = np.arange(D)[:, None, None]
    rgba[:, 3][(planes < front) & known] = 0.0
    on_front = (planes == front) & known
    on_back = (planes == back) & known & (f > 0)
    rgba[:, 3][on_front] = np.broadcast_to(a_front, on_front.shape)[on_front]
    rgba[:, 3][on_back] = np.broadcast_to(a_back, on_back.shape)[on_back]
    # the photo shares the grid camera's pose: every plane takes it alike
    on = (on_front | on_back) & seen
    for c in range(3):
        rgba[:, c][on] = np.broadcast_to(photo[..., c], on.shape)[on]
    return known


def _extend_seen(colour: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """(D, H, W, 3) plane colours with each plane pixel no photo saw (seen (D, H, W) False)
    given the colour of the nearest one that a photo saw on its plane (grey where none
    did): the edges of the photos extended, not a flat colour the fit cannot reach."""
    from scipy.ndimage import distance_transform_edt

    out = np.full_like(colour, 0.5)
    for i in range(len(colour)):
        if seen[i].all():
            out[i] = colour[i]
        elif seen[i].any():
            iy, ix = distance_transform_edt(~seen[i], return_distances=False, return_indices=True)
            out[i] = colour[i][iy, ix]
    return out


def _adam(params, lr: float) -> torch.optim.Optimizer:
    # the fused kernel is several times faster on the CPU for tensors of this size
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.Adam(params, lr=lr)


def fit(model: MpiModel, views: list[tuple[Camera, np.ndarray]], background: np.ndarray, opt: FitOptions, progress=None,
        grids: list[torch.Tensor] | None = None) -> list[float]:
    """Optimize the MPI on `views` [(camera, (h, w, 3) float32 photo)]; returns the losses.
    grids: the views' view_grids where the caller has them."""
    from ...render.losses import ssim

    torch.manual_seed(opt.seed)
    rng = np.random.default_rng(opt.seed)
    bg = torch.from_numpy(np.asarray(background, np.float32))
    optim = _adam(model.parameters(), opt.lr)
    targets = [torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1))) for _, img in views]
    if grids is None:
        grids = view_grids(model.grid, views)
    losses = []
    prune_step = int(opt.prune_at * opt.iterations) if opt.prune_alpha > 0 else -1
    for step in range(opt.iterations):
        if step == prune_step:
            prune(model, opt.prune_alpha)
        colour, alpha = torch.sigmoid(model.colour), torch.sigmoid(model.alpha)
        loss = 0.0
        for k in rng.choice(len(views), size=min(opt.views_per_step, len(views)), replace=False):
            rgb = over(*warp(colour, alpha.squeeze(1), grids[k]), bg)
            target = targets[k]
            l1 = (rgb - target).abs().mean()
            photo = (1 - opt.lambda_ssim) * l1 + opt.lambda_ssim * (1 - ssim(rgb.permute(1, 2, 0), target.permute(1, 2, 0)))
            loss = loss + photo / min(opt.views_per_step, len(views))
        loss = loss + alpha_priors(alpha.squeeze(1), opt.lambda_tv, opt.lambda_sparsity)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        for g in optim.param_groups:
            g["lr"] = opt.lr * (0.1 ** (step / max(1, opt.iterations)))  # exponential decay to a tenth
        optim.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress(step, losses[-1])
    if opt.prune_alpha > 0 and opt.iterations == 0:
        prune(model, opt.prune_alpha)
    if opt.colour_sweeps > 0:
        solve_colours(model, views, background, opt.colour_sweeps, opt.colour_prior, grids)
    return losses


def solve_colours(model: MpiModel, views: list[tuple[Camera, np.ndarray]], background: np.ndarray, sweeps: int,
                  prior: float, grids: list[torch.Tensor] | None = None) -> None:
    """Move the plane colours towards the least-squares fit of `views` with the alphas
    held, in place: `sweeps` simultaneous (SIRT) sweeps. The rendered colour is linear in
    the plane colours, C = sum_i w_i c_i + T b with w_i the plane weights; each sweep
    moves every plane pixel's colour by the views' residuals t - C carried back onto it,
    each weighted by w_i, over the same sum of w_i times the pixel's coverage plus
    `prior`, which corrects a pixel that one plane shows by its whole residual (prior 0)
    and shares it among the planes that show it together. The sum is about the number of
    views that see the plane pixel, so `prior` is a pull towards the current colour worth
    that many views: a pixel few views see, such as in the pad, where a wrong alpha lets
    their residuals bake in, moves less. A gradient step moves a logit by about the
    learning rate; a sweep moves a colour all the way where many views see it. grids: the
    views' view_grids where the caller has them (the fit does)."""
    bg = torch.from_numpy(np.asarray(background, np.float32))
    if grids is None:
        grids = view_grids(model.grid, views)
    targets = [torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1), np.float32)) for _, img in views]
    with torch.no_grad():
        alpha = torch.sigmoid(model.alpha).squeeze(1)
        colour = torch.sigmoid(model.colour)
    for _ in range(sweeps):
        num, den = torch.zeros_like(colour), torch.zeros_like(alpha)
        c, a = colour.clone().requires_grad_(), alpha.clone().requires_grad_()
        for g, t in zip(grids, targets):
            wc, wa = warp(c, a, g)
            with torch.no_grad():
                rgb, cover, wt = composite(wc, wa, bg)
            # the warp is linear in the planes: its backward carries target pixels back
            # onto the plane pixels they sample (the transpose of the warp)
            back_c, back_a = torch.autograd.grad((wc, wa), (c, a), (wt[:, None] * (t - rgb)[None], wt * cover[None]))
            num += back_c
            den += back_a
        with torch.no_grad():
            step = num / (den + prior).clamp_min(1e-6)[:, None]
            colour = torch.where(den[:, None] > 1e-4, colour + step, colour).clamp(1e-4, 1 - 1e-4)
    with torch.no_grad():
        model.colour.copy_(torch.logit(colour))


# an alpha logit this low is 0 in the stored uint8 and has no gradient left to revive it
DEAD_LOGIT = -30.0


def prune(model: MpiModel, threshold: float) -> int:
    """Make the plane pixels with alpha below `threshold` transparent; returns how many.

    The fit is too short for the sparsity prior to drive faint alphas to zero (Adam moves a
    logit at most about lr a step), and the fog they leave costs the renderer most of its
    time: a pixel passes every faintly opaque plane before it is covered."""
    with torch.no_grad():
        faint = torch.sigmoid(model.alpha) < threshold
        model.alpha[faint] = DEAD_LOGIT
    return int(faint.sum())


def working_camera(cam: Camera, max_size: int) -> Camera:
    """`cam` scaled so that its longest side is at most `max_size` pixels."""
    s = min(1.0, max_size / max(cam.width, cam.height))
    return cam.scaled(max(1, round(cam.width * s)), max(1, round(cam.height * s))) if s < 1 else cam

