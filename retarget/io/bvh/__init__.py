"""BVH motion capture files: reader (:mod:`.parse`), forward kinematics and conversion to
HumanMotion (:mod:`.kinematics`), writer (:mod:`.write`), on the clip of :mod:`.clip`.

The reader accepts any joint hierarchy, any per-joint channel order, End Sites, tabs or spaces
and CRLF line endings. Every problem with a file raises ``MotionFileError`` naming the file,
the line and (for MOTION data) the frame; frames are counted from 0, lines from 1.

Conventions (as in LAFAN1, see docs/REFERENCES.md):
- a joint's local rotation is the product of its rotation channels in channel order
  (intrinsic), e.g. ``Zrotation Yrotation Xrotation`` gives R = Rz(a) Ry(b) Rx(c), degrees;
- position channels replace the matching component of the joint's OFFSET (the root's
  position channels are absolute: adding the OFFSET as well would double the translation);
- quaternions are wxyz (``stubborn.motionlib.quat``).
"""

from .clip import (
    CHANNEL_AXIS,
    CM_TO_M,
    LAFAN1_JOINT_NAMES,
    POSITION_CHANNELS,
    ROTATION_CHANNELS,
    Y_UP_TO_Z_UP,
    BvhClip,
)
from .kinematics import bvh_fk, is_lafan1_skeleton, to_human_motion
from .parse import parse_bvh, parse_bvh_text
from .write import format_bvh, write_bvh, write_clip

__all__ = [
    "CHANNEL_AXIS",
    "CM_TO_M",
    "LAFAN1_JOINT_NAMES",
    "POSITION_CHANNELS",
    "ROTATION_CHANNELS",
    "Y_UP_TO_Z_UP",
    "BvhClip",
    "bvh_fk",
    "format_bvh",
    "is_lafan1_skeleton",
    "parse_bvh",
    "parse_bvh_text",
    "to_human_motion",
    "write_bvh",
    "write_clip",
]
