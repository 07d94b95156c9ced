"""The pixels no proxy covers, where the capture has no plain background.

A planar, mesh or LDI proxy leaves pixels empty where a view looks beyond what the photos
and depth maps hold (past the end of the capture, above a far wall). A flat colour there
draws hard-edged grey shapes into the frame; the covered pixels' colours carried smoothly
into the empty region (Telea's inpainting, OpenCV) look like the blur a photo's edge
would, and score better. Where the capture does have a plain background (the object
captures ingest detects) or the user named a colour, that colour is right and stays.
"""

from __future__ import annotations

import numpy as np

from . import RenderResult

EMPTY_ALPHA = 0.5  # a pixel covered less than this is empty
INPAINT_RADIUS_PX = 3  # neighbourhood Telea's method weighs around each filled pixel


def extends_into_empty(choice: str, detected) -> bool:
    """Whether a proxy stage's `background` choice (render.BackgroundChoice) with the
    capture's detected plain background (ingest's Manifest.background, or None) asks for
    the empty pixels to be filled from the covered ones: `auto` with none detected."""
    return choice == "auto" and detected is None


def extend_into_empty(result: RenderResult) -> RenderResult:
    """`result` with the rgb of its empty pixels (alpha < EMPTY_ALPHA) inpainted from the
    covered ones around them; the covered pixels, alpha and depth unchanged (the filled
    pixels still count as uncovered). A frame with nothing covered is returned as it is."""
    import cv2

    empty = result.alpha < EMPTY_ALPHA
    if not empty.any() or empty.all():
        return result
    u8 = np.clip(np.round(result.rgb * 255.0), 0, 255).astype(np.uint8)
    filled = cv2.inpaint(u8, empty.astype(np.uint8), INPAINT_RADIUS_PX, cv2.INPAINT_TELEA)
    rgb = result.rgb.copy()
    rgb[empty] = filled[empty].astype(np.float32) / 255.0
    return RenderResult(rgb, result.alpha, result.depth)


class EmptyExtended:
    """A renderer whose empty pixels are filled by extend_into_empty; everything else
    (render_without where the renderer has it, its attributes, read or set) is the wrapped
    renderer's."""

    def __init__(self, renderer):
        object.__setattr__(self, "renderer", renderer)

    def __setattr__(self, name, value):
        setattr(self.renderer, name, value)  # a setting of the renderer (the mesh's blend, ...)

    def render(self, camera) -> RenderResult:
        return extend_into_empty(self.renderer.render(camera))

    def __getattr__(self, name):
        inner = getattr(self.renderer, name)  # AttributeError where the renderer lacks it
        if name == "render_without":
            return lambda camera, left_out: extend_into_empty(inner(camera, left_out))
        return inner


def with_empty_extended(renderer, choice: str, detected):
    """`renderer` wrapped in EmptyExtended where extends_into_empty(choice, detected)."""
    return EmptyExtended(renderer) if extends_into_empty(choice, detected) else renderer
