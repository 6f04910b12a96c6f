"""Read source motion files (BVH, AMASS npz) into the source-independent `HumanMotion`, and clean
it of motion no human makes (`cleaning`) before the IK."""

from .amass import NotAMotionError, read_amass
from .bvh import BvhClip, parse_bvh, to_human_motion, write_clip
from .cleaning import SourceCleanParams, SourceRepairs, clean_source
from .human import (
    HumanMotion,
    MotionFileError,
    SourceRange,
    clip_name,
    local_pose,
    world_pose,
)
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
    "SourceCleanParams",
    "SourceRange",
    "SourceRepairs",
    "clean_source",
    "clip_name",
    "detect_source_format",
    "find_motion_files",
    "local_pose",
    "parse_bvh",
    "read_amass",
    "read_motion",
    "to_human_motion",
    "world_pose",
    "write_clip",
]
