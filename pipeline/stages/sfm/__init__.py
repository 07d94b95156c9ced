"""sfm: structure from motion with pycolmap (pipeline.stages.sfm.stage), its final robust
bundle adjustment (refine) and the typed reader of its artifact (SfmScene)."""

from .stage import STAGE, SceneFrame, SfmScene, read_sfm

__all__ = ["STAGE", "SceneFrame", "SfmScene", "read_sfm"]
