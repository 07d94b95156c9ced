"""Layered depth images: layer merging, reference choice, z-buffered splatting, hole
filling from the background only, the stage end to end and a camera far outside."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.geometry.camera import Camera, intrinsics, look_at
from pipeline.methods.ldi.render import (
    GAP_RADIUS, LayeredDepthImage, LdiRenderer, close_cracks, fill_holes, gaps_in_fronts, splat, vote_surfaces,
)
from pipeline.methods.ldi.layers import merge_layers
from pipeline.methods.ldi.samples import count_seen_through, order_by_pixel_and_depth, samples_in_reference
from pipeline.methods.ldi.references import choose_references, coverage, coverage_quality, facility_location, improve_by_swaps, view_samples
from pipeline.methods.ldi.layer_arrays import front_colour_from_photo, kept_layers, with_inferred_fronts, without_seen_through
from pipeline.methods.ldi.stage import LdiParams, build_ldi


def cam_at(eye, target=(0.0, 0.0, 0.0), w=40, h=30, f=40.0):
    eye = np.asarray(eye, float)
    R = look_at(eye, np.asarray(target, float), np.array([0.0, -1.0, 0.0]))
    return Camera(intrinsics(f, f, w / 2, h / 2), R, -R @ eye, w, h)


def test_merge_layers_separates_surfaces_and_averages_one_surface():
    # pixel 0: two samples of one surface (z 2.0, 2.02) and one behind (z 3); pixel 2: one sample
    pix = np.array([0, 0, 0, 2])
    z = np.array([2.0, 2.02, 3.0, 5.0])
    color = np.array([[1.0, 0, 0], [0.0, 0, 1], [0, 1, 0], [1, 1, 1]])
    w = np.array([1.0, 3.0, 1.0, 1.0])
    offsets, depth, col, support = merge_layers(pix, z, color, w, np.arange(len(pix)), 3, 0.02, 4, 0.5)
    assert offsets.tolist() == [0, 2, 2, 3]
    np.testing.assert_allclose(depth, [(2.0 + 3 * 2.02) / 4, 3.0, 5.0], rtol=1e-6)
    np.testing.assert_allclose(col[0], [0.25, 0, 0.75], rtol=1e-6)
    np.testing.assert_allclose(support, [4, 1, 1])
    # one layer: only the front surface stays (Chen & Williams)
    offsets1, depth1, _, _ = merge_layers(pix, z, color, w, np.arange(len(pix)), 3, 0.02, 1, 0.5)
    assert offsets1.tolist() == [0, 1, 1, 2] and depth1[0] == pytest.approx(2.015)
    # the same samples stored in another order and visited through it: the same layers
    stored = np.array([3, 1, 0, 2])
    again = merge_layers(pix[stored], z[stored], color[stored], w[stored], np.argsort(stored), 3, 0.02, 4, 0.5)
    for a, b in zip(again, (offsets, depth, col, support)):
        np.testing.assert_array_equal(a, b)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_samples_in_reference_are_the_views_pixels_unprojected_and_projected(seed):
    """The fused kernel against Camera.unproject, project and in_frame: random depths (some
    missing) of a view seen by a reference turned and moved beside it."""
    rng = np.random.default_rng(seed)
    src = cam_at((0.0, 0.0, -5.0))
    ref = cam_at((rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-6, -4)), w=32, h=24, f=30.0)
    depth = rng.uniform(3.0, 7.0, (src.height, src.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    rgb = rng.integers(0, 256, (src.height, src.width, 3)).astype(np.uint8)
    pix, z, color, weight = samples_in_reference(depth, rgb, np.linalg.inv(src.K), src.R, src.t, ref.R, ref.t, ref.K, ref.width, ref.height)
    i, j = np.nonzero(depth > 0)
    pts = src.unproject(np.stack([j + 0.5, i + 0.5], 1), depth[i, j].astype(np.float64))
    uv, zr = ref.project(pts)
    inside = ref.in_frame(uv, zr)
    assert len(pix) == len(i) and ((pix >= 0) == inside).all()
    px = np.floor(uv[inside]).astype(np.int64)
    assert (pix[inside] == px[:, 1] * ref.width + px[:, 0]).all()
    np.testing.assert_allclose(z[inside], zr[inside], rtol=1e-12)
    # the photo's colours as io.images.read_rgb_float gives them, to the bit
    np.testing.assert_array_equal(color[inside], rgb[i[inside], j[inside]].astype(np.float32) / 255.0)
    a, b = pts[inside] - src.center, pts[inside] - ref.center
    cos = np.sum(a * b, 1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    np.testing.assert_allclose(weight[inside], np.clip(cos, 0.05, 1.0), rtol=1e-9)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_seen_through_counts_the_layer_points_a_view_sees_a_farther_surface_behind(seed):
    """The fused kernel against Camera.unproject, project and in_frame: random layers of a
    reference and random depths (some missing) of a view moved and turned beside it."""
    rng = np.random.default_rng(seed)
    ref = cam_at((0.0, 0.0, -5.0), w=16, h=12, f=16.0)
    src = cam_at((rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-6, -4)), w=20, h=15, f=20.0)
    per_pixel = rng.integers(0, 3, ref.width * ref.height)
    offsets = np.concatenate([[0], np.cumsum(per_pixel)]).astype(np.int64)
    layer_z = rng.uniform(3.0, 7.0, offsets[-1]).astype(np.float32)
    depth = rng.uniform(3.0, 8.0, (src.height, src.width)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0.0
    out = np.zeros(len(layer_z))
    count_seen_through(offsets, layer_z, ref.width, np.linalg.inv(ref.K), ref.R, ref.t, depth, src.K, src.R, src.t, 0.02, out)
    pixel = np.repeat(np.arange(ref.width * ref.height), per_pixel)
    uv = np.stack([pixel % ref.width + 0.5, pixel // ref.width + 0.5], 1)
    pts = ref.unproject(uv, layer_z.astype(np.float64))
    uv_src, z_src = src.project(pts)
    inside = src.in_frame(uv_src, z_src)
    expected = np.zeros(len(layer_z))
    px = np.floor(uv_src[inside]).astype(np.int64)
    expected[inside] = depth[px[:, 1], px[:, 0]] > z_src[inside] * 1.02
    np.testing.assert_array_equal(out, expected)


def test_free_space_drops_the_floater_in_front_of_a_wall_and_keeps_the_surface_hidden_behind_it():
    """A reference's pixel with three layers, each view of a wall seeing it at about 10 m: a
    floater at 5 m (support 1) that the three see through goes, the wall (support 3) and a
    surface at 12 m behind it, which the views do not see (support 1), stay."""
    ref = cam_at((0.0, 0.0, -10.0))
    views = []
    for x in (-1.0, 1.0, 2.0):
        cam = cam_at((x, 0.0, -10.0))
        i, j = np.mgrid[0 : cam.height, 0 : cam.width]
        rays = (np.stack([j.ravel() + 0.5, i.ravel() + 0.5, np.ones(i.size)], 1) @ np.linalg.inv(cam.K).T) @ cam.R
        wall = (10.0 / rays[:, 2]).reshape(i.shape)  # z-depth of the plane z = 0: rays reach it at depth 10 / their world z
        views.append((cam, wall.astype(np.float32)))
    p = 15 * ref.width + 20
    offsets = np.zeros(ref.width * ref.height + 1, np.int64)
    offsets[p + 1 :] = 3
    layers = (offsets, np.array([5.0, 10.0, 12.0], np.float32), np.eye(3, dtype=np.float32), np.array([1.0, 3.0, 1.0], np.float32))
    kept_offsets, depth, color, support = without_seen_through(ref, layers, views, 2.0, 0.02)
    assert np.diff(kept_offsets)[p] == 2 and kept_offsets[-1] == 2
    np.testing.assert_array_equal(depth, [10.0, 12.0])
    np.testing.assert_array_equal(color, np.eye(3, dtype=np.float32)[1:])
    np.testing.assert_array_equal(support, [3.0, 1.0])
    # the ratio: three views seeing through outweigh a support of 1 only where ratio * 1 < 3
    assert without_seen_through(ref, layers, views, 3.0, 0.02)[0][-1] == 3


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(0, 400), n_pixels=st.integers(1, 50))
def test_samples_are_ordered_by_pixel_then_depth_as_lexsort_orders_them(seed, n, n_pixels):
    rng = np.random.default_rng(seed)
    pix = rng.integers(0, n_pixels, n).astype(np.int64)
    z = rng.choice([1.0, 2.0, 2.5, 3.0], n) if seed % 2 else rng.random(n)  # ties, or none
    np.testing.assert_array_equal(order_by_pixel_and_depth(pix, z, n_pixels), np.lexsort((z, pix)))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_pixels=st.integers(1, 40))
def test_layers_kept_and_fronts_added_keep_every_pixels_other_layers_in_order(seed, n_pixels):
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 4, n_pixels)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    m = int(offsets[-1])
    depth = rng.uniform(1, 5, m).astype(np.float32)
    color = rng.uniform(0, 1, (m, 3)).astype(np.float32)
    support = rng.uniform(0.5, 3, m).astype(np.float32)
    keep = rng.random(m) < 0.6
    o, d, c, s = kept_layers((offsets, depth, color, support), keep)
    for p in range(n_pixels):
        mine = np.arange(offsets[p], offsets[p + 1])[keep[offsets[p]:offsets[p + 1]]]
        np.testing.assert_array_equal(d[o[p]:o[p + 1]], depth[mine])
        np.testing.assert_array_equal(c[o[p]:o[p + 1]], color[mine])
    empty = np.diff(o) == 0
    new_depth = rng.uniform(1, 5, int(empty.sum()))
    new_color = rng.uniform(0, 1, (int(empty.sum()), 3))
    o2, d2, c2, s2 = with_inferred_fronts((o, d, c, s), empty, new_depth, new_color)
    assert (np.diff(o2) == np.where(empty, 1, np.diff(o))).all()
    np.testing.assert_allclose(d2[o2[:-1][empty]], new_depth.astype(np.float32))
    np.testing.assert_allclose(c2[o2[:-1][empty]], new_color.astype(np.float32))
    assert (s2[o2[:-1][empty]] == 0).all()
    for p in np.nonzero(~empty)[0]:
        np.testing.assert_array_equal(d2[o2[p]:o2[p + 1]], d[o[p]:o[p + 1]])
        np.testing.assert_array_equal(s2[o2[p]:o2[p + 1]], s[o[p]:o[p + 1]])


def test_the_front_layer_takes_the_reference_photo_colour_the_layers_behind_keep_theirs():
    # 3 pixels: two layers, none, one layer
    offsets = np.array([0, 2, 2, 3])
    color = np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [0.3, 0.3, 0.3]])
    photo = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]])  # (1, 3, 3)
    out = front_colour_from_photo(offsets, color, photo)
    np.testing.assert_array_equal(out, [[1.0, 0.0, 0.0], [0.2, 0.2, 0.2], [0.0, 0.0, 1.0]])
    assert color[0, 0] == 0.1, "the input is left as it was"


def _wall_depth(cam: Camera, z_wall: float = 0.0) -> np.ndarray:
    """(H, W) depth of cam's view of the plane z = z_wall (0 where it misses it)."""
    j, i = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    rays = np.c_[j.ravel(), i.ravel(), np.ones(j.size)] @ np.linalg.inv(cam.K).T @ cam.R  # world directions, z_cam = 1
    t = (z_wall - cam.center[2]) / rays[:, 2]
    return np.where(t > 0, t, 0.0).reshape(cam.height, cam.width)


def test_references_are_spread_over_the_capture():
    cams = [cam_at((np.cos(a) * 3, 0.0, np.sin(a) * 3)) for a in np.linspace(0, np.pi, 11)]
    refs = choose_references(cams, [np.zeros((30, 40))] * 11, 3, "spread")
    assert len(refs) == 3 and 5 in refs, "the central camera first"
    assert 0 in refs and 10 in refs, "then the two ends"


def test_path_references_are_the_views_that_see_what_the_path_sees(monkeypatch):
    # a row of cameras facing a wall at z = 0; the path flies past the left end only
    cams = [cam_at((x, 0.0, -3.0), target=(x, 0.0, 0.0)) for x in np.linspace(-4, 4, 9)]
    depths = [_wall_depth(c) for c in cams]
    path = [cam_at((x, 0.0, -2.5), target=(x, 0.0, 0.0)) for x in np.linspace(-4, -2.5, 12)]
    refs = choose_references(cams, depths, 2, "path", path)
    assert refs == [0, 1], refs
    spread = choose_references(cams, depths, 2, "spread", path)
    assert spread != refs
    # as many references as cameras: all of them, without measuring the path's coverage
    import pipeline.methods.ldi.references as references

    monkeypatch.setattr(references, "coverage_quality", None)
    assert choose_references(cams, depths, 9, "path", path) == choose_references(cams, depths, 12, "path", path) == list(range(9))
    monkeypatch.undo()
    # a path that sees none of what the views saw: the references spread instead
    away = [cam_at((0.0, 0.0, -3.0), target=(0.0, 0.0, -10.0))]
    assert choose_references(cams, depths, 3, "path", away) == choose_references(cams, depths, 3, "spread")


def test_coverage_counts_only_the_front_surface():
    # the frame sees the near wall (z = 0); a candidate whose samples lie on a wall behind
    # it (z = 2), as if it saw through, covers nothing where the near wall's samples are
    frame = cam_at((0.0, 0.0, -3.0), target=(0.0, 0.0, 0.0))
    near, far = cam_at((0.2, 0.0, -3.0), target=(0.2, 0.0, 0.0)), cam_at((-0.2, 0.0, -3.0), target=(-0.2, 0.0, 0.0))
    q = coverage_quality([near, far], [view_samples(near, _wall_depth(near)), view_samples(far, _wall_depth(far, 2.0))], [frame])
    assert (q[0] > 0.9).mean() > 0.5 and not (q[1][q[0] > 0] > 0).any()


def test_facility_location_adds_what_the_chosen_do_not_cover():
    quality = np.array([
        [1.0, 1.0, 0.0, 0.0],
        [0.9, 0.9, 0.1, 0.0],  # nearly the first again
        [0.0, 0.0, 0.8, 0.8],
        [0.0, 0.0, 0.0, 0.0],  # adds nothing
    ])
    assert facility_location(quality, 2) == [0, 2]
    assert facility_location(quality, 4) == [0, 2], "once 0 and 2 are chosen, rows 1 and 3 add nothing"


def test_a_swap_finds_the_set_the_greedy_order_misses():
    quality = np.array([
        [0.6, 0.6, 0.6, 0.6],  # the best single row, a poor partner for either other
        [1.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 1.0],
    ])
    greedy = facility_location(quality, 2)
    assert sorted(greedy) == [0, 1] and coverage(quality, greedy) == pytest.approx(3.2)
    assert sorted(improve_by_swaps(quality, greedy)) == [1, 2]


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 6))
def test_swaps_keep_the_count_and_never_lower_the_coverage(seed, k):
    quality = np.random.default_rng(seed).random((8, 30)) ** 3
    greedy = facility_location(quality, k)
    swapped = improve_by_swaps(quality, greedy)
    assert len(swapped) == len(set(swapped)) == len(greedy)
    assert coverage(quality, swapped) >= coverage(quality, greedy)
    # no single swap raises it further
    left = [c for c in range(8) if c not in swapped]
    for i in range(len(swapped)):
        for c in left:
            assert coverage(quality, swapped[:i] + [c] + swapped[i + 1:]) <= coverage(quality, swapped) * (1 + 1e-9) + 1e-12


def test_splat_keeps_the_nearest_surface_and_fill_uses_the_background():
    u = np.array([10.5, 10.5], np.float32)
    v = np.array([10.5, 10.5], np.float32)
    z = np.array([5.0, 2.0], np.float32)
    size = np.array([3.0, 1.0], np.float32)
    color = np.array([[0, 0, 1], [1, 0, 0]], np.float32)
    zbuf, rgb, shown = splat(u, v, z, size, color, 20, 20)
    assert zbuf[10, 10] == 2.0 and rgb[10, 10, 0] == 1.0 and shown[10, 10] == 1, "near surface wins"
    assert shown[9, 9] == 0 and shown[0, 0] == -1
    assert zbuf[9, 9] == 5.0 and rgb[9, 9, 2] == 1.0, "the far splat covers its footprint"
    # a hole between a near (left) and a far (right) region is filled from the far one
    zb = np.full((5, 5), np.inf, np.float32)
    col = np.zeros((5, 5, 3), np.float32)
    zb[:, :2], col[:, :2] = 1.0, (1, 0, 0)
    zb[:, 3:], col[:, 3:] = 9.0, (0, 0, 1)
    zb, col = fill_holes(zb, col, 1)
    assert (zb[:, 2] == 9.0).all() and (col[:, 2] == (0, 0, 1)).all()


def test_splat_keeps_a_receding_surface_in_place():
    """A row of samples one pixel apart whose depth grows along the row (a wall seen
    obliquely), coloured by their column: each pixel shows its own sample's colour. The
    nearest sample alone would win every pixel its square overlaps and shift the row by a
    pixel towards the far side."""
    n = 40
    u = np.arange(n, dtype=np.float32) + 0.5
    v = np.full(n, 5.5, np.float32)
    z = (10.0 * (1.0 + 0.002 * np.arange(n))).astype(np.float32)  # 0.2 % deeper a pixel
    size = np.full(n, 1.05, np.float32)
    color = np.repeat((np.arange(n, dtype=np.float32) / n)[:, None], 3, 1)
    zbuf, rgb, shown = splat(u, v, z, size, color, n, 11)
    inner = np.arange(1, n - 1)
    np.testing.assert_allclose(rgb[5, inner, 0], inner / n, atol=1e-4)
    assert (zbuf[5, inner] == z[inner - 1]).all() and (shown[5, inner] == inner - 1).all(), "depth and index: the nearest sample's"


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 300))
def test_splat_shows_the_nearest_surface_as_a_mix_of_its_own_samples(seed, n):
    """Random samples on two surfaces far apart in depth (z in [1, 1.01] and [3, 3.03]),
    the near ones red-ish, the far ones blue-ish: every covered pixel's depth is the nearest
    sample reaching it, and its colour a mix of only the samples within BLEND_DEPTH of that."""
    rng = np.random.default_rng(seed)
    u, v = (rng.random(n) * 12).astype(np.float32), (rng.random(n) * 10).astype(np.float32)
    far = rng.random(n) < 0.5
    z = np.where(far, 3.0 + 0.03 * rng.random(n), 1.0 + 0.01 * rng.random(n)).astype(np.float32)
    size = (1.0 + 2.0 * rng.random(n)).astype(np.float32)
    color = np.where(far[:, None], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]).astype(np.float32)
    color[:, 1] = rng.random(n)
    zbuf, rgb, shown = splat(u, v, z, size, color, 12, 10)
    covered = np.isfinite(zbuf)
    assert ((shown >= 0) == covered).all()
    assert (zbuf[covered] == z[shown[covered]]).all(), "the depth is the nearest sample's"
    near = zbuf < 2.0
    assert np.allclose(rgb[near][:, 0], 1.0, atol=1e-5) and np.allclose(rgb[near][:, 2], 0.0, atol=1e-5)
    assert np.allclose(rgb[covered & ~near][:, 0], 0.0, atol=1e-5) and np.allclose(rgb[covered & ~near][:, 2], 1.0, atol=1e-5)
    assert (rgb[covered, 1] >= color[:, 1].min() - 1e-5).all() and (rgb[covered, 1] <= color[:, 1].max() + 1e-5).all()
    assert (rgb[~covered] == 0).all()


def test_close_cracks_closes_a_crack_in_a_near_surface_and_keeps_an_edge():
    """A near surface (z 1, red) over the left 6 columns with a one-pixel crack through
    which the far surface (z 3, blue) shows, and one empty pixel; the far surface on the
    right: the crack and the empty pixel take the near surface, the edge stays."""
    z = np.full((8, 10), 3.0, np.float32)
    z[:, :6] = 1.0
    rgb = np.zeros((8, 10, 3), np.float32)
    rgb[:, :6, 0], rgb[:, 6:, 2] = 1.0, 1.0
    shown = np.arange(80, dtype=np.int32).reshape(8, 10)
    z[3, 2], rgb[3, 2] = 3.0, (0, 0, 1)  # the crack
    z[5, 3], rgb[5, 3], shown[5, 3] = np.inf, 0, -1  # a pixel no sample reached
    before = z.copy()
    close_cracks(z, rgb, shown)
    assert z[3, 2] == 1.0 and tuple(rgb[3, 2]) == (1, 0, 0) and shown[3, 2] >= 0
    assert z[5, 3] == 1.0 and tuple(rgb[5, 3]) == (1, 0, 0) and shown[5, 3] >= 0
    changed = before != z
    changed[3, 2] = changed[5, 3] = False
    assert not changed.any(), "the edge between the surfaces is no crack"


def _vote(depths, inferred, weights, layers=None):
    """vote_surfaces over one row of pixels: depths (K, N) (inf = empty), inferred (K, N)
    bool, weights (K,); reference i's colour is i in every channel."""
    z = np.asarray(depths, np.float32)[:, None, :]
    k, _, n = z.shape
    rgb = np.broadcast_to(np.arange(k, dtype=np.float32)[:, None, None, None], (k, 1, n, 3)).copy()
    lay = np.zeros((k, 1, n), np.int32) if layers is None else np.asarray(layers, np.int32)[:, None, :]
    inf = np.asarray(inferred, bool)[:, None, :]
    out = vote_surfaces(tuple(z), tuple(rgb), tuple(lay), tuple(inf), np.asarray(weights, np.float64))
    return out[0][0], out[1][0, :, 0], out[2][0], out[3][0]


def test_the_vote_blends_agreeing_references_by_weight_and_keeps_the_nearer_where_two_disagree():
    inf = np.inf
    # pixels: both agree; they disagree (farther behind, then in front); only the farther
    # sees it; the nearer's surface inferred; neither sees it
    z, rgb, lay, inferred = _vote(
        [[2.0, 2.0, 2.0, inf, 2.0, inf], [2.02, 5.0, 1.0, 3.0, 5.0, inf]],
        [[False, False, False, False, True, False], [False] * 6], [3.0, 1.0],
        layers=[[1, 0, 0, -1, 0, -1], [0, 2, 2, 1, 1, -1]])
    np.testing.assert_allclose(rgb[:5], [0.25, 0.0, 0.0, 1.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(z, [2.0, 2.0, 2.0, 3.0, 5.0, inf])
    assert lay.tolist() == [0, 0, 0, 1, 1, -1]
    assert not inferred.any(), "the inferred surface gave way to an observed one"


def test_the_surface_two_farther_references_agree_on_outvotes_the_nearest():
    inf = np.inf
    # pixels: the two farther agree in front of the nearest and outweigh it; they agree
    # behind it and outweigh it; all three disagree; one of the two is inferred (no vote);
    # the nearest alone, inferred, is all there is
    z, rgb, _, inferred = _vote(
        [[4.0, 2.0, 4.0, 4.0, 4.0], [2.0, 4.0, 2.0, 2.0, inf], [2.02, 4.04, 3.0, 2.0, inf]],
        [[False, False, False, False, True], [False] * 5, [False, False, False, True, False]], [1.5, 1.0, 1.0])
    np.testing.assert_allclose(z[:4], [2.0, 4.0, 4.0, 4.0])
    np.testing.assert_allclose(rgb[:2], [1.5, 1.5], rtol=1e-6)
    np.testing.assert_allclose(rgb[2], 0.0)
    np.testing.assert_allclose(rgb[3], 0.0)
    assert z[4] == 4.0 and inferred.tolist() == [False] * 4 + [True]


def test_inferred_surfaces_do_not_vote_but_blend_where_an_observed_one_wins():
    # the nearest inferred at the depth of the third; the second observes another surface:
    # only observed references vote, so the second's surface (weight 1) and the third's
    # (weight 0.5) are compared, and the inferred nearest blends into the winner only
    # where it agrees with it
    z, rgb, _, inferred = _vote([[2.0, 2.0], [3.0, 3.0], [2.0, 3.0]], [[True, True], [False, False], [False, False]],
                                [2.0, 1.0, 0.5])
    np.testing.assert_allclose(z, [3.0, 3.0])
    np.testing.assert_allclose(rgb, [1.0, (1.0 + 2 * 0.5) / 1.5], rtol=1e-6)
    assert not inferred.any()


def _plane_scene():
    """A front square at z = 2 over a back plane at z = 4 (world), seen from two cameras."""
    ref = cam_at((0.0, 0.0, -0.001), target=(0.0, 0.0, 1.0))
    side = cam_at((1.2, 0.0, 0.0), target=(0.0, 0.0, 3.0))

    def depth_for(cam):
        rays = cam.pixel_rays()
        c = cam.center
        # intersect with the planes z = 2 (|x|, |y| < 0.3) and z = 4
        t_front = (2.0 - c[2]) / (rays[..., 2] * 1.0)
        p_front = c + rays * t_front[..., None]
        front = (np.abs(p_front[..., 0]) < 0.3) & (np.abs(p_front[..., 1]) < 0.3)
        t_back = (4.0 - c[2]) / rays[..., 2]
        t = np.where(front, t_front, t_back)  # t is z-depth (camera z = 1 rays)
        rgb = np.where(front[..., None], np.array([255, 0, 0]), np.array([0, 0, 255]))
        return t.astype(np.float32), rgb.astype(np.uint8)

    return ref, side, depth_for


def test_layers_recover_the_surface_hidden_in_the_reference():
    ref, side, depth_for = _plane_scene()
    views = [(c, *depth_for(c)) for c in (ref, side)]
    offsets, depth, color, _ = build_ldi(ref, views, LdiParams(layers=4))
    per_pixel = np.diff(offsets)
    centre = (ref.height // 2) * ref.width + ref.width // 2
    assert per_pixel[centre] == 2, "front square and the back plane behind it"
    np.testing.assert_allclose(depth[offsets[centre]:offsets[centre + 1]], [2.001, 4.001], rtol=1e-3)
    offsets1, _, _, _ = build_ldi(ref, views, LdiParams(layers=1))
    assert np.diff(offsets1).max() == 1


def test_a_camera_far_outside_renders_what_it_can():
    ref, side, depth_for = _plane_scene()
    views = [(c, *depth_for(c)) for c in (ref, side)]
    offsets, depth, color, _ = build_ldi(ref, views, LdiParams())
    color8 = np.clip(np.round(color * 255), 0, 255).astype(np.uint8)
    proxy = LdiRenderer([LayeredDepthImage(ref, offsets, depth, color8)], radius=1.0)
    near = proxy.render(ref)
    assert near.alpha.mean() > 0.95
    away = cam_at((0.0, 0.0, -50.0), target=(0.0, 0.0, -100.0))  # looking away from the scene
    res = proxy.render(away)
    assert res.rgb.shape == (30, 40, 3) and res.alpha.mean() == 0.0
    assert np.isfinite(res.rgb).all()


@pytest.mark.slow
def test_ldi_end_to_end_and_layers_one(small_depth_run):
    import json

    from conftest import SMALL_DEPTH
    from pipeline.core.config import build_config
    from pipeline.core.run import run_pipeline

    photos, wd = small_depth_run
    # 10 views at 80x60: a surface behind the front one is seen, and confirmed, by few of
    # them, so the LDI takes every depth the depth stage kept (ldi.min_consistent 2)
    fast = SMALL_DEPTH + ("path.duration=1", "path.fps=10", "ldi.min_consistent=2")
    scores = {}
    for layers in (1, 4):
        cfg = build_config(None, fast + (f"ldi.layers={layers}",), {("run", "method"): "ldi"})
        records, arts = run_pipeline(photos, wd, cfg, with_eval=True, show_progress=False)
        assert "ldi" in [r.stage for r in records]
        info = json.loads(arts["ldi"].file("ldi.json").read_text())
        assert info["references"] and all(r["covered"] > 0.5 for r in info["references"])
        # fill_uncovered (the default) gives every pixel the depth samples miss a front sample
        assert all(r["filled"] > 0 and abs(r["covered"] + r["filled"] - 1.0) < 1e-9 for r in info["references"])
        scores[layers] = (json.loads((wd / "out" / "metrics.json").read_text())["heldout"]["psnr"], info)
        assert (wd / "out" / "flythrough.mp4").stat().st_size > 5_000
    assert max(r["layered"] for r in scores[1][1]["references"]) == 0.0
    assert max(r["layered"] for r in scores[4][1]["references"]) > 0.0
    # depth at half resolution here: about 17.5 dB; the layers must not cost quality
    assert scores[1][0] > 16.0 and scores[4][0] > scores[1][0] - 0.2, (scores[1][0], scores[4][0])


def test_where_references_disagree_the_nearest_stays_unless_only_the_other_observed():
    cam = cam_at((0.0, 0.0, -5.0))
    beside = cam_at((0.3, 0.0, -5.0))
    n = cam.width * cam.height
    offsets = np.arange(n + 1)

    def ldi(at, z, rgb, support):
        color = np.tile(np.array(rgb, np.uint8), (n, 1))
        return LayeredDepthImage(at, offsets, np.full(n, z, np.float32), color, support=np.full(n, support, np.float32))

    # the nearest reference's surface inferred, the other's observed behind it: the observed one
    near_inferred, far_observed = ldi(cam, 2.0, (255, 0, 0), 0.0), ldi(beside, 4.0, (0, 0, 255), 1.0)
    out = LdiRenderer([near_inferred, far_observed], radius=1.0).render(cam)
    centre = (slice(8, 22), slice(8, 32))  # where both references' planes reach
    assert (out.rgb[centre][..., 2] > 0.99).all() and (out.depth[centre] > 3.5).all()  # its plane is slanted in cam
    # both observed: the nearest reference's surface stays though the other's is nearer (the
    # other's own resampling error: both are built from the same views' samples)
    nearest_far, other_near = ldi(cam, 4.0, (0, 0, 255), 1.0), ldi(beside, 2.0, (255, 0, 0), 1.0)
    out = LdiRenderer([nearest_far, other_near], radius=1.0).render(cam)
    assert (out.rgb[..., 2] > 0.99).all() and (out.depth == 4.0).all()


def test_layers_behind_show_only_where_no_reference_front_reaches():
    """A band of the nearest reference's pixels holds a red front at z 2 and a blue layer
    behind at z 4; seen from a camera beside it the band's front shifts farther than its
    back, so a few pixels see only the back. Alone, the reference shows its layer behind
    there (a disocclusion it fills); with a second reference whose green front reaches those
    pixels, that front shows instead: a reference's layers behind its front do not show in
    front of the other reference's front surface."""
    def parallel(x):
        return cam_at((x, 0.0, -5.0), target=(x, 0.0, 0.0))

    ref, target, other = parallel(0.0), parallel(0.25), parallel(0.8)
    w, h = ref.width, ref.height
    band = np.zeros((h, w), bool)
    band[:, 10:20] = True
    counts = np.where(band.ravel(), 2, 0)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    k = int(band.sum())
    depth = np.tile(np.array([2.0, 4.0], np.float32), k)
    color = np.tile(np.array([[255, 0, 0], [0, 0, 255]], np.uint8), (k, 1))
    layered = LayeredDepthImage(ref, offsets, depth, color, support=np.ones(2 * k, np.float32))
    n = w * h
    green = LayeredDepthImage(other, np.arange(n + 1), np.full(n, 2.0, np.float32), np.tile(np.array([0, 255, 0], np.uint8), (n, 1)),
                              support=np.ones(n, np.float32))

    alone, shown = LdiRenderer([layered], radius=1.0).render_with_layers(target)
    behind = shown == 1
    assert behind.sum() >= h, "some pixels see only the layer behind"
    assert (alone.rgb[behind][:, 2] > 0.99).all() and (alone.depth[behind] > 3.5).all()
    pair, shown_pair = LdiRenderer([layered, green], radius=1.0).render_with_layers(target)
    assert (pair.rgb[behind][:, 1] > 0.99).all() and (shown_pair[behind] == 0).all(), "the other reference's front"
    assert np.allclose(pair.depth[behind], 2.0, rtol=0.05)


def test_a_layer_behind_beside_a_front_at_its_depth_is_a_gap_in_that_front():
    """Empty front pixels whose layer behind lies at the depth of a front a few pixels away
    are gaps in that front (the hole fill continues it); where the only fronts near are
    nearer (the occluder), or the same-depth front is farther away than GAP_RADIUS, the
    layer behind is a disocclusion and shows."""
    h, w = 20, 40
    zbuf = np.full((h, w), np.inf, np.float32)
    zbuf[:, :10] = 4.0  # a far surface's front on the left
    zbuf[:, 30:] = 2.0  # a near occluder's front on the right
    z_behind = np.full((h, w), np.inf, np.float32)
    z_behind[:, 10:30] = 4.2  # the layer behind, at about the far surface's depth
    gap = gaps_in_fronts(zbuf, z_behind)
    assert gap[:, 10 : 10 + GAP_RADIUS].all(), "beside the far front at its depth: a gap in it"
    assert not gap[:, 10 + GAP_RADIUS :].any(), "farther from it, or beside the occluder only: a disocclusion"
    assert not gap[:, :10].any() and not gap[:, 30:].any(), "pixels a front reaches are no gaps"
    z_behind[:, 10:30] = 5.0  # well behind the far front: a surface it hid
    assert not gaps_in_fronts(zbuf, z_behind).any()


def test_a_farther_reference_fills_only_what_the_nearest_two_miss():
    target = cam_at((0.0, 0.0, -5.0))
    w, h = target.width, target.height
    n = w * h
    left = (np.arange(n) % w) < w // 2

    def ldi(cam, mask, rgb):
        offsets = np.concatenate([[0], np.cumsum(mask)])
        k = int(mask.sum())
        return LayeredDepthImage(cam, offsets, np.full(k, 4.0, np.float32), np.tile(np.array(rgb, np.uint8), (k, 1)),
                                 support=np.ones(k, np.float32))

    near = [ldi(target, left, (255, 0, 0)), ldi(target, left, (255, 0, 0))]
    far = ldi(cam_at((0.4, 0.0, -5.0)), np.ones(n, bool), (0, 0, 255))
    out = LdiRenderer(near + [far], radius=1.0).render(target)
    assert (out.rgb[:, : w // 2 - 1, 0] > 0.99).all(), "the nearest references keep what they see"
    assert (out.rgb[:, w // 2 + 1 : w - 6, 2] > 0.99).all(), "the farther one fills the rest"


def test_the_number_of_references_follows_the_capture_unless_given():
    from pipeline.methods.ldi.stage import MAX_REFERENCES, reference_count

    auto = LdiParams()
    assert reference_count(auto, 7) == 7
    assert reference_count(auto, 28) == 28
    assert reference_count(auto, 62) == 62
    assert reference_count(auto, 175) == MAX_REFERENCES
    assert reference_count(auto, 400) == MAX_REFERENCES
    assert reference_count(LdiParams(references=3), 400) == 3


def test_a_reference_gathers_from_its_nearest_views_or_all():
    from pipeline.methods.ldi.stage import source_views

    cams = [cam_at((np.cos(a) * 3, 0.0, np.sin(a) * 3)) for a in np.linspace(0, np.pi, 11)]
    assert source_views(cams, 4, 3, 3.0) == [3, 4, 5], "itself and its neighbours on the arc"
    assert source_views(cams, 0, 4, 3.0) == [0, 1, 2, 3], "at the arc's end, the views beside it"
    assert source_views(cams, 4, 0, 3.0) == list(range(11)) == source_views(cams, 4, 11, 3.0) == source_views(cams, 4, 50, 3.0)


def test_the_renderer_blends_the_nearest_references_by_inverse_view_cost():
    # references of one plane, each of one grey level: where they agree the render is the
    # mean of the blended ones weighted by 1 / view cost; beyond the two nearest only those
    # about as near as the nearest join, and blend=1 shows the nearest alone
    from pipeline.render import view_costs

    target = cam_at((0.0, 0.0, -5.0))
    n = target.width * target.height
    centre = (target.height // 2, target.width // 2)
    levels = np.array([60, 120, 240, 30])

    def render(xs, blend):
        cams = [cam_at((x, 0.0, -5.0)) for x in xs]
        ldis = [LayeredDepthImage(c, np.arange(n + 1), np.full(n, 9.0, np.float32), np.full((n, 3), g, np.uint8)) for c, g in zip(cams, levels)]
        w = 1.0 / view_costs(cams, target, 1.0)
        return LdiRenderer(ldis, radius=1.0, blend=blend).render(target).rgb[centre][0] * 255, w

    near, w = render((0.10, -0.12, 0.13, -0.14), 4)  # four about as near: all blend
    assert near == pytest.approx(np.dot(w, levels) / w.sum(), abs=0.05)
    far, w = render((0.10, -0.12, 0.40, -0.60), 4)  # the third and fourth 4-6 times as far
    assert far == pytest.approx(np.dot(w[:2], levels[:2]) / w[:2].sum(), abs=0.05)
    two, w = render((0.10, -0.12, 0.13, -0.14), 2)
    assert two == pytest.approx(np.dot(w[:2], levels[:2]) / w[:2].sum(), abs=0.05)
    assert render((0.10, -0.12, 0.13, -0.14), 1)[0] == pytest.approx(levels[0], abs=0.05)
    with pytest.raises(ValueError, match="at least"):
        LdiRenderer([], radius=1.0, blend=0)
