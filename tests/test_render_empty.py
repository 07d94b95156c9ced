"""The pixels no proxy covers (pipeline.render.empty): filled from the covered ones where
the capture has no plain background, left as the background colour otherwise."""

import numpy as np
import pytest

from pipeline.render import RenderResult
from pipeline.render.empty import EmptyExtended, extend_into_empty, extends_into_empty, with_empty_extended


def _half_covered(h=40, w=60):
    """A frame whose left half is covered in a vertical ramp of red and whose right half
    is empty, drawn in the grey background."""
    rgb = np.full((h, w, 3), 0.5, np.float32)
    alpha = np.zeros((h, w), np.float32)
    ramp = np.linspace(0.1, 0.9, h, dtype=np.float32)[:, None]
    rgb[:, : w // 2, 0] = ramp
    rgb[:, : w // 2, 1:] = 0.0
    alpha[:, : w // 2] = 1.0
    depth = np.where(alpha > 0, 2.0, 0.0).astype(np.float32)
    return RenderResult(rgb, alpha, depth)


def test_empty_pixels_take_the_colours_of_the_covered_ones_beside_them():
    frame = _half_covered()
    out = extend_into_empty(frame)
    h, w = frame.alpha.shape
    np.testing.assert_array_equal(out.rgb[:, : w // 2], frame.rgb[:, : w // 2])  # covered: untouched
    np.testing.assert_array_equal(out.alpha, frame.alpha)  # still counted as uncovered
    np.testing.assert_array_equal(out.depth, frame.depth)
    # next to the edge the empty pixels continue the ramp (Telea averages a few pixels around each one, so within 0.05), not grey
    edge = out.rgb[:, w // 2]
    np.testing.assert_allclose(edge[:, 0], frame.rgb[:, w // 2 - 1, 0], atol=0.05)
    assert np.abs(edge[:, 1:]).max() < 0.03
    # the whole empty half is red-dominated and keeps the ramp's order top to bottom
    far = out.rgb[:, -1]
    assert (far[:, 0] > far[:, 1] + 0.05).all()
    assert np.corrcoef(far[:, 0], np.arange(h))[0, 1] > 0.9


def test_a_frame_fully_covered_or_fully_empty_is_returned_as_it_is():
    frame = _half_covered()
    full = RenderResult(frame.rgb, np.ones_like(frame.alpha), frame.depth)
    none = RenderResult(frame.rgb, np.zeros_like(frame.alpha), frame.depth)
    assert extend_into_empty(full) is full
    assert extend_into_empty(none) is none


@pytest.mark.parametrize("choice, detected, fills", [
    ("auto", None, True), ("auto", (1.0, 1.0, 1.0), False), ("grey", None, False), ("white", None, False),
])
def test_only_auto_without_a_plain_background_fills(choice, detected, fills):
    assert extends_into_empty(choice, detected) is fills


class _Blender:
    """A renderer with a leave-one-out render, as the photo-blending ones have."""

    def __init__(self):
        self.sources = 3

    def render(self, camera):
        return _half_covered()

    def render_without(self, camera, left_out):
        return _half_covered()


class _Plain:
    def render(self, camera):
        return _half_covered()


def test_the_wrapper_fills_every_render_and_passes_the_rest_through():
    wrapped = with_empty_extended(_Blender(), "auto", None)
    assert isinstance(wrapped, EmptyExtended)
    assert wrapped.sources == 3
    wrapped.sources = 2  # settings reach the wrapped renderer
    assert wrapped.renderer.sources == 2 and "sources" not in vars(wrapped)
    w = 60
    assert wrapped.render(None).rgb[0, -1, 0] != 0.5
    assert wrapped.render_without(None, "v0").rgb[0, -1, 0] != 0.5
    # a renderer without a leave-one-out render has none wrapped either (the fit stage asks)
    assert getattr(with_empty_extended(_Plain(), "auto", None), "render_without", None) is None
    plain = _Blender()
    assert with_empty_extended(plain, "grey", None) is plain
    assert plain.render(None).rgb[0, w - 1, 0] == 0.5
