"""The stages every method shares: photos in, camera path and video out.

ingest -> sfm -> split -> [depth] -> <the method's proxy stage> -> fit, path -> video, evaluate.
Each method's own stages live in pipeline/methods/<name>/.
"""

from __future__ import annotations

from .depth import STAGE as DEPTH
from .evaluate import STAGE as EVALUATE
from .fit import STAGE as FIT
from .ingest import STAGE as INGEST
from .path import STAGE as PATH
from .sfm import STAGE as SFM
from .split import STAGE as SPLIT
from .video import STAGE as VIDEO

SHARED_STAGES = (INGEST, SFM, SPLIT, DEPTH, FIT, PATH, VIDEO, EVALUATE)
