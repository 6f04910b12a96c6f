"""Turn a `HumanMotion` into per-frame pose targets of the robot's bodies (`IKTargets`)."""

from .bodymap import BodyMap, body_map_for, load_body_map
from .calibration import CalibrationParams
from .contacts import ANCHOR, FLAT, HEEL, NONE, TOE, ContactParams
from .planting import blend_frames, fade_weights
from .targets import IKTargets, build_targets

__all__ = [
    "ANCHOR",
    "FLAT",
    "HEEL",
    "NONE",
    "TOE",
    "BodyMap",
    "CalibrationParams",
    "ContactParams",
    "IKTargets",
    "blend_frames",
    "body_map_for",
    "build_targets",
    "fade_weights",
    "load_body_map",
]
