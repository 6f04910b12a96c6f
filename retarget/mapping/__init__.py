"""Turn a `HumanMotion` into per-frame pose targets of the robot's bodies (`IKTargets`)."""

from .bodymap import BodyMap, body_map_for, load_body_map
from .calibration import CalibrationParams
from .contacts import ANCHOR, FLAT, HEEL, NONE, TOE, ContactParams
from .planting import blend_frames, fade_weights
from .support import Support, SupportBox, SupportParams, estimate_support
from .targets import IKTargets, LowTrunkParams, build_targets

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
    "LowTrunkParams",
    "Support",
    "SupportBox",
    "SupportParams",
    "blend_frames",
    "body_map_for",
    "build_targets",
    "estimate_support",
    "fade_weights",
    "load_body_map",
]
