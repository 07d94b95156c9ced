"""sfm: structure from motion with pycolmap (pipeline.stages.sfm.stage), its final robust
bundle adjustment (refine) and the typed reader of its artifact (SfmScene)."""

from .scene import SceneFrame, SfmScene, read_sfm
from .stage import STAGE

__all__ = ["STAGE", "SceneFrame", "SfmScene", "read_sfm"]
