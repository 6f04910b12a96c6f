"""Per-clip check of the body map's orientation offsets against the data: 180-degree twist flips.

BVH skeletons agree that bones lie along a local axis but not on which way the other two axes
point: LAFAN1's legs have local Z to the body's right, other exporters (and some synthetic
generators) put it to the left. A limb frame twisted 180 degrees about its bone would make the IK
turn the foot upside down. For every mapped body this module measures, over the clip, whether the
robot's lateral axis (y, body left) implied by the offset agrees with the body's lateral direction
seen in the joint positions (left minus right hip or shoulder); where it clearly disagrees, the
offset is composed with a half turn about the bone axis. Real LAFAN1 and AMASS need no flip.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...motionlib import quat as Q
from ..io import HumanMotion
from .bodymap import BodyMap


@dataclass(frozen=True)
class CalibrationParams:
    flip_below: float = -0.3  # mean cosine between implied and observed lateral axes that flips


def calibrated_offsets(
    human: HumanMotion, bmap: BodyMap, params: CalibrationParams = CalibrationParams()
) -> tuple[np.ndarray, list[str]]:
    """(K, 4) wxyz offsets for bmap.bodies, and the robot bodies whose offset was flipped."""
    pos, quat = human.joint_pos_w, human.joint_quat_w
    lower = set(bmap.root_chain.segments) | {bmap.root}
    refs = {}
    for key, (left, right) in (("lower", bmap.lateral_lower), ("upper", bmap.lateral_upper)):
        d = pos[:, human.index(left)] - pos[:, human.index(right)]
        refs[key] = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    offsets, flipped = [], []
    for body in bmap.bodies:
        j = human.index(body.orientation_joint)
        ref = refs["lower" if body.joint in lower else "upper"]
        lateral = Q.rotate(
            quat[:, j],
            np.broadcast_to(Q.rotate(body.offset, np.array([0.0, 1.0, 0.0])), (len(ref), 3)),
        )
        agreement = float(np.mean(np.sum(lateral * ref, axis=-1)))
        offset = body.offset
        if agreement < params.flip_below:
            axis = _bone_axis(human, j)
            offset = Q.mul(
                np.concatenate([[0.0], axis]), offset
            )  # half turn about the bone, human frame
            flipped.append(body.robot)
        offsets.append(offset)
    return np.stack(offsets), flipped


def _bone_axis(human: HumanMotion, j: int) -> np.ndarray:
    """(3,) unit axis of joint j's local frame along its bone (snapped to the nearest frame axis).

    The bone goes to the first child with a nonzero offset; a leaf uses its incoming segment.
    """
    pos, quat = human.joint_pos_w, human.joint_quat_w
    children = [
        c
        for c in np.flatnonzero(human.parents == j)
        if np.linalg.norm(human.rest_offsets[c]) > 1e-6
    ]
    d = pos[:, children[0]] - pos[:, j] if children else pos[:, j] - pos[:, human.parents[j]]
    local = Q.rotate(Q.conj(quat[:, j]), d).mean(axis=0)
    axis = np.zeros(3)
    k = int(np.argmax(np.abs(local)))
    axis[k] = np.sign(local[k]) or 1.0
    return axis
