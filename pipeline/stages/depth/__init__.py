"""depth: multi-view stereo depth maps (pipeline.stages.depth.stage), the CPU plane sweep
(mvs) and the typed reader of its artifact (DepthMaps)."""

from .stage import STAGE, DepthMaps, read_depth

__all__ = ["STAGE", "DepthMaps", "read_depth"]
