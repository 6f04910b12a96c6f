"""A parsed BVH clip and the file conventions its readers and writers share (see the package)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
CHANNEL_AXIS = {name: i for i, name in enumerate(POSITION_CHANNELS)} | {
    name: i for i, name in enumerate(ROTATION_CHANNELS)
}

LAFAN1_JOINT_NAMES = (
    "Hips",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToe",
    "Spine", "Spine1", "Spine2", "Neck", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
)  # fmt: skip

# Y-up -> Z-up: x' = x, y' = -z, z' = y. A +90 degree rotation about X (det +1).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
CM_TO_M = 0.01


@dataclass
class BvhClip:
    """A parsed BVH file, in the file's own frame and units.

    Attributes:
        joint_names: (J,) joint names in file (depth-first) order; End Sites are not joints.
        parents: (J,) int, parent index per joint, -1 for a root; parents[j] < j.
        offsets: (J, 3) file units (LAFAN1: cm), OFFSET of each joint in its parent's frame.
        channels: J tuples of channel names, e.g. ("Zrotation", "Yrotation", "Xrotation").
        frame_time: seconds per frame.
        motion: (T, C) float64 raw channel values (positions in file units, rotations in degrees),
            columns in joint order then channel order.
        path: the file it was read from (or "<string>").
        end_sites: joint index -> (3,) End Site OFFSET in that joint's frame, file units.
    """

    joint_names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    frame_time: float
    motion: np.ndarray
    path: str = "<string>"
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def channel_columns(self) -> list[range]:
        """Column range of ``motion`` holding each joint's channels, (J,) ranges."""
        columns, start = [], 0
        for names in self.channels:
            columns.append(range(start, start + len(names)))
            start += len(names)
        return columns
