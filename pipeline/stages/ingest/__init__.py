"""ingest: photos, a video or a COLMAP project in; the photos as stored for every later
stage, their EXIF focal lengths and hashes out (stage.py). sources.py tells the inputs
apart, photos.py decodes and stores photos, video.py picks a video's frames."""

from .photos import ALPHA_BACKGROUND, decode_rgb8
from .sources import Source, find_source
from .stage import STAGE, Manifest, Photo, read_manifest

__all__ = ["ALPHA_BACKGROUND", "STAGE", "Manifest", "Photo", "Source", "decode_rgb8", "find_source", "read_manifest"]
