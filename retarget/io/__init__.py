"""Read source motion files (BVH, AMASS npz) into the source-independent `HumanMotion`."""

from .amass import NotAMotionError, read_amass
from .bvh import BvhClip, parse_bvh, to_human_motion, write_clip
from .human import HumanMotion, MotionFileError, SourceRange, clip_name
from .sources import (
    SOURCE_FORMATS,
    detect_source_format,
    find_motion_files,
    read_motion,
)

__all__ = [
    "SOURCE_FORMATS",
    "BvhClip",
    "HumanMotion",
    "MotionFileError",
    "NotAMotionError",
    "SourceRange",
    "clip_name",
    "detect_source_format",
    "find_motion_files",
    "parse_bvh",
    "read_amass",
    "read_motion",
    "to_human_motion",
    "write_clip",
]
