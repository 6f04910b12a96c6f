"""Per-clip check of the body map's orientation offsets against the data: 180-degree twist flips.

BVH skeletons agree that bones lie along a local axis but not on which way the other two axes
point: LAFAN1's legs have local Z to the body's right, other exporters (and some synthetic
generators) put it to the left. A limb frame twisted 180 degrees about its bone would make the IK
turn the foot upside down. For every mapped body this module measures, over the clip, whether the
robot's lateral axis (y, body left) implied by the offset agrees with the body's lateral direction
seen in the joint positions (left minus right hip or shoulder); where it clearly disagrees, the
offset is composed with a half turn about the bone axis. Real LAFAN1 and AMASS need no flip.

Bone alignment (`align_human` / `align_robot` in the map): a body whose frame does not lie along
the human joint's frame the way the offset assumes gets the offset turned, per clip, by the
smallest rotation that brings its robot bone (default pose, body frame) onto the human bone (mean
over the clip, in the orientation joint's frame). The G1 torso is one rigid block from the waist
to the shoulders, while LAFAN1's Spine2 is the upper thoracic segment, which leans forward of the
trunk in a standing spine (5-11 degrees on four real clips): following it, the robot leaned
forward (waist pitch at its limit half the time) with its shoulders 3 cm ahead of the human's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...motionlib import quat as Q
from ...motionlib.robot import RobotGeometry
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


def aligned_offsets(
    human: HumanMotion, bmap: BodyMap, robot: RobotGeometry, offsets: np.ndarray
) -> np.ndarray:
    """(K, 4) wxyz: `offsets` (K, 4) of bmap.bodies with the bones the map names aligned (module
    docstring). With R_robot = R_human * offset * C, the robot bone d (body frame) follows the
    human bone b (joint frame) when C turns d onto offset^-1 b."""
    out = offsets.copy()
    for k, body in enumerate(bmap.bodies):
        if not body.align_human:
            continue
        start, end = (_human_point(human, spec) for spec in body.align_human)
        j = human.index(body.orientation_joint)
        bone = Q.rotate(Q.conj(human.joint_quat_w[:, j]), end - start).mean(axis=0)
        a, b = (robot.point(spec) for spec in body.align_robot)
        robot_bone = robot.body_rot[body.robot].T @ (b - a)
        human_bone = Q.rotate(Q.conj(offsets[k]), bone)  # in the robot body's frame
        out[k] = Q.normalize(Q.mul(offsets[k], turn(robot_bone, human_bone)))
    return out


def turn(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(4,) wxyz: the smallest rotation taking direction a (3,) onto direction b (3,)."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    q = np.concatenate([[1.0 + float(a @ b)], np.cross(a, b)])
    if q[0] < 1e-9:  # opposite: a half turn about an axis perpendicular to a
        q = np.concatenate([[0.0], np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])])
    return Q.normalize(q)


def _human_point(human: HumanMotion, spec: str) -> np.ndarray:
    """(T, 3) m: a joint's track, or the midpoint of "a+b"."""
    return np.mean([human.joint_pos_w[:, human.index(n)] for n in spec.split("+")], axis=0)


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
