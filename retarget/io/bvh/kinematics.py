"""Forward kinematics of a BVH clip (every frame at once) and its conversion to HumanMotion."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ....motionlib import quat as Q
from ..human import HumanMotion
from .clip import (
    CHANNEL_AXIS,
    CM_TO_M,
    LAFAN1_JOINT_NAMES,
    ROTATION_CHANNELS,
    Y_UP_TO_Z_UP,
    BvhClip,
)

_AXES = np.eye(3)


def _axis_quat(axis: int, degrees: np.ndarray) -> np.ndarray:
    """(T,) degrees about X/Y/Z (axis 0/1/2) -> (T, 4) wxyz."""
    half = np.deg2rad(degrees) / 2.0
    return np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * _AXES[axis]], axis=1)


def _local_transform(clip: BvhClip, joint: int, columns: range) -> tuple[np.ndarray, np.ndarray]:
    """Local rotation (T, 4) wxyz and translation (T, 3) file units of one joint, all frames."""
    T = clip.num_frames
    rotation = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    translation = np.tile(clip.offsets[joint], (T, 1))
    for name, column in zip(clip.channels[joint], columns):
        values = clip.motion[:, column]
        if name in ROTATION_CHANNELS:
            # Intrinsic: each later channel rotates about the already-rotated axes (right-multiply).
            rotation = Q.mul(rotation, _axis_quat(CHANNEL_AXIS[name], values))
        else:
            translation[:, CHANNEL_AXIS[name]] = values  # replaces the OFFSET component
    return rotation, translation


def bvh_fk(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of every frame at once, in the file's frame and units.

    Returns:
        pos: (T, J, 3) joint positions, file units (LAFAN1: cm, Y-up).
        quat: (T, J, 4) wxyz world orientation of each joint's frame (unit norm; the sign is
            not canonicalised, so it is continuous in time wherever the channels are).
    """
    T, J = clip.num_frames, clip.num_joints
    pos = np.empty((T, J, 3))
    quat = np.empty((T, J, 4))
    for j, columns in enumerate(clip.channel_columns()):
        rotation, translation = _local_transform(clip, j, columns)
        p = int(clip.parents[j])
        if p >= j:
            raise ValueError(
                f"joint {j} ({clip.joint_names[j]}) has parent {p}: parents must come first"
            )
        if p < 0:
            quat[:, j], pos[:, j] = rotation, translation
        else:
            quat[:, j] = Q.mul(quat[:, p], rotation)
            pos[:, j] = pos[:, p] + Q.rotate(quat[:, p], translation)
    return pos, Q.normalize(quat)


def is_lafan1_skeleton(joint_names: list[str]) -> bool:
    return sorted(joint_names) == sorted(LAFAN1_JOINT_NAMES)


def _snap_fps(frame_time: float) -> float:
    """1 / frame_time, snapped to a whole number within 0.01 Hz: BVH writes 6 decimals (0.033333 s is 30 fps)."""
    fps = 1.0 / frame_time
    return float(round(fps)) if abs(fps - round(fps)) < 1e-2 else fps


def to_human_motion(clip: BvhClip, name: str | None = None) -> HumanMotion:
    """Convert a Y-up centimetre BVH clip (LAFAN1) to a Z-up metre HumanMotion.

    With C = Y_UP_TO_Z_UP (x' = x, y' = -z, z' = y, a +90 degree rotation about X, det +1)
    and q_c its quaternion:
        joint_pos_w  = C pos / 100                 # (T, J, 3) metres, Z-up
        joint_quat_w = q_c * q * conj(q_c)         # (T, J, 4) wxyz
        rest_offsets = C offsets / 100             # (J, 3) metres (the root's is its file OFFSET)
    The conjugation re-expresses each joint's local frame in Z-up as well, so the converted
    rest offsets and orientations compose exactly as the file's did:
    joint_pos_w[child] = joint_pos_w[parent] + R(joint_quat_w[parent]) rest_offsets[child],
    and all-zero rotation channels give identity orientations. Bones along local +X stay along +X.
    """
    pos, quat = bvh_fk(clip)
    q_c = Q.from_matrix(Y_UP_TO_Z_UP)
    lafan = is_lafan1_skeleton(clip.joint_names)
    return HumanMotion(
        name=name if name is not None else Path(clip.path).stem,
        source_file=clip.path,
        source_format="lafan1-bvh" if lafan else "bvh",
        fps=_snap_fps(clip.frame_time),
        joint_names=list(clip.joint_names),
        parents=clip.parents.copy(),
        joint_pos_w=pos @ Y_UP_TO_Z_UP.T * CM_TO_M,
        joint_quat_w=Q.mul(Q.mul(q_c, quat), Q.conj(q_c)),
        rest_offsets=clip.offsets @ Y_UP_TO_Z_UP.T * CM_TO_M,
        meta={"frame_time": clip.frame_time, "bvh_channels": [list(c) for c in clip.channels]},
    )
