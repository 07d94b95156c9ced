"""Thin-plate filling of missing depth (pipeline.methods.ldi.depth_fill) and the LDI
front-layer completion built on it."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.methods.ldi.depth_fill import thin_plate_fill
from pipeline.methods.ldi.layers import merge_layers
from pipeline.methods.ldi.layer_arrays import complete_front_layer


def _plane_inverse_depth(h, w, a=0.002, b=-0.001, c=0.4):
    j, i = np.meshgrid(np.arange(w), np.arange(h))
    return c + a * j + b * i


def test_a_hole_inside_a_plane_is_filled_with_the_plane():
    inv = _plane_inverse_depth(60, 80)
    known = np.ones_like(inv, bool)
    known[10:50, 15:70] = False
    known[30:35, 40:45] = True  # an island of depth inside the hole
    np.testing.assert_allclose(thin_plate_fill(inv, known), inv, atol=1e-9)


def test_a_plane_continues_out_to_the_image_border_within_the_known_range():
    """A corner without depth takes the plane that slopes into it (a harmonic fill would
    level off towards the border); where the plane would leave the known values' range
    (a strip along the border whose inverse depth lies below every known one), the fill
    stops at that range."""
    inv = _plane_inverse_depth(60, 80)
    known = np.ones_like(inv, bool)
    known[:20, :30] = False
    out = thin_plate_fill(inv, known)
    assert np.abs(out - inv).max() < 0.01 * np.ptp(inv)
    known = np.ones_like(inv, bool)
    known[:, :10] = False
    out = thin_plate_fill(inv, known)
    lo = inv[known].min()
    np.testing.assert_allclose(out[~known], np.maximum(inv[~known], lo), atol=0.01 * np.ptp(inv))


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.01, 0.6))
def test_the_fill_stays_between_the_known_extremes_and_keeps_known_values(seed, share):
    rng = np.random.default_rng(seed)
    values = rng.uniform(0.1, 2.0, (24, 32))
    known = rng.random((24, 32)) < share
    known[rng.integers(24), rng.integers(32)] = True
    out = thin_plate_fill(values, known)
    np.testing.assert_array_equal(out[known], values[known])
    assert np.isfinite(out).all()
    assert out.min() >= values[known].min() - 1e-9 and out.max() <= values[known].max() + 1e-9


def test_a_single_known_pixel_fills_the_image_with_its_value():
    values = np.zeros((20, 20))
    known = np.zeros((20, 20), bool)
    values[5, 7], known[5, 7] = 1.5, True
    np.testing.assert_allclose(thin_plate_fill(values, known), 1.5)
    assert (thin_plate_fill(values, np.zeros_like(known)) == 0).all()


def test_front_layer_completion_keeps_observed_samples_and_fills_the_rest():
    h, w = 4, 5
    rgb = np.random.default_rng(0).random((h, w, 3))
    # pixel 0: two surfaces; pixel 6 and 7: one each; every other pixel empty
    pix = np.array([0, 0, 6, 7])
    z = np.array([2.0, 3.0, 2.0, 2.0])
    color = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.5, 0.5, 0.5]])
    offsets, depth, col, support = merge_layers(pix, z, color, np.ones(4), np.arange(len(pix)), h * w, 0.02, 4, 0.5)
    o2, d2, c2, s2 = complete_front_layer((offsets, depth, col, support), rgb)
    counts = np.diff(o2)
    assert counts[0] == 2 and (counts[1:] == 1).all()
    np.testing.assert_allclose(d2[o2[0]:o2[1]], [2.0, 3.0])
    np.testing.assert_allclose(c2[o2[6]], [0, 0, 1.0])
    filled = np.setdiff1d(np.arange(h * w), [0, 6, 7])
    np.testing.assert_allclose(d2[o2[filled]], 2.0)  # every known front surface is at 2
    np.testing.assert_allclose(c2[o2[filled]], rgb.reshape(-1, 3)[filled])
    assert (s2[o2[filled]] == 0).all() and (s2[o2[[0, 6, 7]]] > 0).all()


def test_a_small_island_off_the_surface_is_a_floater_and_one_on_it_is_kept():
    h, w = 50, 50
    rgb = np.full((h, w, 3), 0.25)
    pix = list(range(0, 10 * w))  # rows 0-9: a surface at depth 2
    z = [2.0] * len(pix)
    floater, on_surface = 30 * w + 10, 30 * w + 40  # isolated pixels well below it
    pix += [floater, on_surface]
    z += [1.0, 2.05]
    pix, z = np.array(pix), np.array(z)
    color = np.ones((len(pix), 3))
    offsets, depth, col, support = merge_layers(pix, z, color, np.ones(len(pix)), np.arange(len(pix)), h * w, 0.02, 4, 0.5)
    o2, d2, c2, s2 = complete_front_layer((offsets, depth, col, support), rgb)
    assert s2[o2[floater]] == 0 and abs(d2[o2[floater]] - 2.0) < 1e-6 and (c2[o2[floater]] == 0.25).all()
    assert s2[o2[on_surface]] > 0 and d2[o2[on_surface]] == np.float64(2.05).astype(d2.dtype)
    assert (np.diff(o2) == 1).all()


def test_the_fill_takes_large_islands_of_unconfirmed_depth_and_interpolates_elsewhere():
    """Rows 0-9 hold confirmed samples at depth 2; the reference's own unconfirmed depths
    put a 10x10 block at depth 1 (a surface too few views confirm) and a lone pixel at 1
    (speckle): the block keeps its depth as inferred samples, the speckle is interpolated."""
    h, w = 50, 50
    rgb = np.full((h, w, 3), 0.25)
    pix = np.arange(10 * w)
    z = np.full(len(pix), 2.0)
    offsets, depth, col, support = merge_layers(pix, z, np.ones((len(pix), 3)), np.ones(len(pix)), np.arange(len(pix)), h * w, 0.02, 4, 0.5)
    weak = np.zeros((h, w), np.float32)
    weak[30:40, 10:20] = 1.0
    weak[45, 45] = 1.0
    o2, d2, _, s2 = complete_front_layer((offsets, depth, col, support), rgb, weak)
    front = d2[o2[:-1]].reshape(h, w)
    np.testing.assert_allclose(front[30:40, 10:20], 1.0)
    assert (s2[o2[:-1]].reshape(h, w)[30:40, 10:20] == 0).all(), "inferred, not observed"
    weak[45, 45] = 0.0
    o4, d4, _, _ = complete_front_layer((offsets, depth, col, support), rgb, weak)
    assert abs(front[45, 45] - d4[o4[45 * w + 45]]) < 1e-6 and front[45, 45] > 1.05, "a speckle of unconfirmed depth does not pin the fill"
    np.testing.assert_allclose(front[:10], 2.0)
    o3, d3, _, _ = complete_front_layer((offsets, depth, col, support), rgb)
    np.testing.assert_allclose(d3[o3[:-1]], 2.0, err_msg="without them the fill is the confirmed plane")
