"""IK targets of the mapped G1 bodies for every frame of a human motion.

Pipeline (all frames at once): check the skeleton against the map, calibrate orientation offsets
(twist flips, bone alignment), scale the human (`scaling.py`) about the per-clip ground, turn
each mapped joint into a target pose of its robot body, then plant the feet during contacts
(`contacts.py`, `planting.py`) and keep every foot target above the floor. Where the human
stands on something above the floor (a box that is not in the data, `support.py`) the feet are
planted on that surface instead: the per-frame, per-foot ground height `IKTargets.support.ground`
replaces z = 0 for the feet. Where the body is low (crawling, on hands and knees, rolling), the
trunk's orientation weighs more (`LowTrunkParams`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...motionlib import quat as Q
from ...motionlib.robot import RobotGeometry
from ..io import HumanMotion
from . import contacts as C
from . import planting as P
from .bodymap import FEET, BodyMap
from .calibration import CalibrationParams, aligned_offsets, calibrated_offsets
from .scaling import chain_scales, scale_positions
from .support import Support, SupportParams, estimate_support, human_clear


@dataclass(frozen=True)
class LowTrunkParams:
    """The trunk bodies' orientation weight where the body is low. On hands and knees the held
    hands, knees and feet of a human scaled to the G1's proportions do not all fit a trunk
    turned as the human's, and at the body map's weights the IK tilts the trunk to reach them
    (the human square on hands and feet, the robot's torso far to one side); there, a limb
    should give instead. A frame is low where the scaled human's root is below `height` x the
    G1's standing hip height above the ground; the weights of `bodies` are multiplied by `gain`
    there, faded in over `fade` x that height above it."""

    bodies: tuple[str, ...] = ("pelvis", "torso_link")
    height: float = 0.75  # the fidelity's low frames (FidelityParams.low_fraction)
    fade: float = 0.15  # of the standing hip height
    # on the shared ground1_subject4 (90 % low): trunk tilt 3.7 -> 2.9 deg, pelvis axis 4.6 ->
    # 3.6 deg (mean on low frames), keypoint error +0.2 mm; 5 gains no more
    gain: float = 3.0


@dataclass
class IKTargets:
    """Targets of K robot bodies over T frames, and what the cleanup and quality report need.

    bodies: (K,) robot body names; pos (T, K, 3) m body-origin targets; quat (T, K, 4) wxyz;
    position_weight (T, K) (feet weigh more while in contact), orientation_weight (T, K) (the
    trunk's more where the body is low);
    keypoints (T, K, 3) m: the scaled human points the
    bodies' matched points (local_points (K, 3) m in body frames) should reach; contact: foot ->
    (T,) bool; anchor_state: foot -> (T,) int (contacts.NONE/FLAT/TOE/HEEL); ground (m, human z
    mapped to the floor); scales: chain -> factor; flipped: bodies whose offset was turned;
    support: boxes the human stands on and, per foot, the ground height (T,) m under it (0 on the
    floor): the one array every floor check of a foot should use instead of z = 0;
    source_keypoints (T, S, 3) m: the scaled human skeleton drawn by renders, named by
    source_keypoint_names (the bodies' keypoints, then the toes);
    mesh_points (T, K, 3) m: the points the interaction mesh compares the robot's with
    (`_mesh_points`, ik/mink_mesh.py): the human scaled by one factor, not per chain;
    low (T,): how low the body is, 0 upright to 1 on the ground (`_low_fraction`).
    """

    bodies: tuple[str, ...]
    pos: np.ndarray
    quat: np.ndarray
    position_weight: np.ndarray
    orientation_weight: np.ndarray
    keypoints: np.ndarray
    local_points: np.ndarray
    contact: dict
    anchor_state: dict
    ground: float
    scales: dict
    flipped: list
    support: Support | None = None
    source_keypoints: np.ndarray | None = None
    source_keypoint_names: tuple[str, ...] = ()
    mesh_points: np.ndarray | None = None
    low: np.ndarray | None = None

    def ground_height(self, foot: str) -> np.ndarray:
        """(T,) m height of the surface under `foot` (0: the floor)."""
        return self.support.ground[foot] if self.support is not None else np.zeros(self.num_frames)

    @property
    def num_frames(self) -> int:
        return int(self.pos.shape[0])


def _body_low(human: HumanMotion, bmap: BodyMap) -> np.ndarray:
    """(T,) m: the height of the human's lowest joint that is not a foot's (a contact joint or
    below one)."""
    foot = np.zeros(len(human.joint_names), dtype=bool)
    foot[[human.index(j) for j in bmap.contact.values()]] = True
    for j, parent in enumerate(human.parents):  # parents precede children
        foot[j] |= parent >= 0 and foot[parent]
    return human.joint_pos_w[:, ~foot, 2].min(axis=1)


def _low_fraction(robot: RobotGeometry, root: np.ndarray, params: LowTrunkParams) -> np.ndarray:
    """(T,) in [0, 1]: how low the scaled root track root (T, 3) m is (the floor at z = 0), 0
    upright, 1 below `params.height` - `params.fade` of the standing hip height."""
    sole = robot.soles["left"]
    standing = (
        robot.point("left_hip_roll_link+right_hip_roll_link")[2]
        - robot.point(sole.body)[2]
        + sole.height
    )
    return np.clip((params.height * standing - root[:, 2]) / (params.fade * standing) + 1.0, 0, 1)


def _orientation_weights(bmap: BodyMap, low: np.ndarray, params: LowTrunkParams) -> np.ndarray:
    """(T, K) orientation weights: the body map's, the trunk's times `params.gain` where the body
    is low (`low` (T,), `_low_fraction`)."""
    base = np.array([b.orientation_weight for b in bmap.bodies])
    trunk = np.array([b.robot in params.bodies for b in bmap.bodies])
    return base * (1.0 + (params.gain - 1.0) * low[:, None] * trunk)


def _mesh_points(
    human: HumanMotion,
    bmap: BodyMap,
    scaled: np.ndarray,
    s_root: float,
    feet_targets: np.ndarray,
) -> np.ndarray:
    """(T, K, 3) m, what the interaction mesh (ik/mink_mesh.py) compares the robot's points
    with: the human scaled by the one root-chain factor about its root, placed at the scaled
    root (`scaled`, the per-chain scaling of the joints (T, J, 3) m). The per-chain scales fit
    each limb's length to the robot's, which the bodies' targets need, but they bend the
    relations between limbs (hands to knees, elbows to hips) that the mesh keeps. The feet are
    their targets' points instead, `feet_targets` (T, 2, 3) m (the legs are the root chain: the
    same scaling, but planted, above the floor and lifted over it in swing as the targets are);
    with the human's own feet the mesh pulls a swinging foot down onto the floor (swing drag on
    the shared dance clip 4 -> 22 %)."""
    raw = human.joint_pos_w[:, [human.index(b.joint) for b in bmap.bodies]]  # (T, K, 3) m
    root = human.index(bmap.root)
    out = scaled[:, root, None] + s_root * (raw - human.joint_pos_w[:, root, None])
    out[:, [k for k, b in enumerate(bmap.bodies) if b.foot]] = feet_targets
    return out


def build_targets(
    human: HumanMotion,
    bmap: BodyMap,
    robot: RobotGeometry,
    params: C.ContactParams | None = None,
    calibration: CalibrationParams | None = None,
    support_params: SupportParams | None = None,
    low_trunk: LowTrunkParams | None = None,
) -> IKTargets:
    """All IK targets of a clip (see the module docstring); params default to their dataclasses'."""
    params = params if params is not None else C.ContactParams()
    calibration = calibration if calibration is not None else CalibrationParams()
    support_params = support_params if support_params is not None else SupportParams()
    low_trunk = low_trunk if low_trunk is not None else LowTrunkParams()
    bmap.check(human)
    fps = human.fps
    offsets, flipped = calibrated_offsets(human, bmap, calibration)
    offsets = aligned_offsets(human, bmap, robot, offsets)
    scales = chain_scales(bmap, human, robot)
    s_root = scales[bmap.root_chain.name]

    track = {k: human.joint_pos_w[:, human.index(j)] for k, j in bmap.contact.items()}
    planted = {
        part: C.planted_height([track[f"{foot}_{part}"] for foot in FEET], fps, params)
        for part in ("heel", "toe")
    }
    # The human height that maps to the robot's floor: a planted heel (ankle) lands at the robot's
    # ankle height above its sole.
    sole_height = np.mean([robot.soles[f].height for f in FEET])
    ground = planted["heel"] - sole_height / s_root
    scaled = scale_positions(human, bmap, scales, ground)
    scaled_track = {k: scaled[:, human.index(j)] for k, j in bmap.contact.items()}
    scaled_planted = {
        part: C.planted_height([scaled_track[f"{foot}_{part}"] for foot in FEET], fps, params)
        for part in ("heel", "toe")
    }
    support = estimate_support(
        track, scaled_track, planted, scaled_planted, fps, support_params, _body_low(human, bmap)
    )

    K = len(bmap.bodies)
    T = human.num_frames
    pos = np.empty((T, K, 3))
    quat = np.empty((T, K, 4))
    keypoints = np.empty((T, K, 3))
    local = np.stack([robot.local_point(b.robot, b.point_at) for b in bmap.bodies])
    for k, body in enumerate(bmap.bodies):
        q = Q.normalize(
            Q.mul(human.joint_quat_w[:, human.index(body.orientation_joint)], offsets[k])
        )
        keypoints[:, k] = scaled[:, human.index(body.joint)]
        quat[:, k] = q
        pos[:, k] = keypoints[:, k] - Q.rotate(q, np.broadcast_to(local[k], (T, 3)))

    weights = np.tile(np.array([b.position_weight for b in bmap.bodies]), (T, 1))
    contact, anchor_state = {}, {}
    # Segments resting on the floor (knees, hands, pelvis, feet on the instep): low and slow in the
    # source; their bodies are held there. Feet planted on the sole are handled below instead.
    resting = {}
    for k, body in enumerate(bmap.bodies):
        p = human.joint_pos_w[:, human.index(body.joint)]
        resting[k] = C.detect(
            p[:, 2] - planted["toe"], C.horizontal_speed(p, fps), params, resting=True
        )
    for foot in FEET:
        k = next(i for i, b in enumerate(bmap.bodies) if b.foot == foot)
        flags, rise = {}, {}
        on_sole = P.sole_down(quat[:, k], params)
        for part in ("heel", "toe"):
            p = track[f"{foot}_{part}"]
            # rise above the surface under the foot (the floor, or a support box: support.py)
            rise[part] = p[:, 2] - planted[part] - support.ground_human[foot]
            flags[part] = C.detect(rise[part], C.horizontal_speed(p, fps), params) & on_sole
        sole = robot.soles[foot]
        heel_to_toe = Q.rotate(
            quat[:, k], np.broadcast_to(sole.anchors["toe"] - sole.anchors["heel"], (T, 3))
        )
        anchor_state[foot] = C.contact_state(flags["heel"], flags["toe"], heel_to_toe[:, 2] < 0.0)
        contact[foot] = anchor_state[foot] != C.NONE
        g = support.ground[foot]
        pos[:, k], quat[:, k] = P.plant_foot(
            pos[:, k], quat[:, k], anchor_state[foot], sole, fps, params, g
        )
        # On its toes with the ankle slow too (crouching, kneeling), the human foot pivots about
        # the toe: a target whose pitch and yaw follow it swings the robot foot about its held
        # point, so the whole planted pose is held where it came to rest instead.
        ankle = track[f"{foot}_heel"]
        on_toes = (anchor_state[foot] == C.TOE) & (
            C.horizontal_speed(ankle, fps) < params.toe_hold_speed
        )
        if on_toes.any():
            pos[:, k], quat[:, k] = P.hold_resting(
                pos[:, k], quat[:, k], on_toes, fps, params, whole_pose=True
            )
        # what the scaled human foot clears: the smaller rise of its two joints
        lift = (
            params.swing_clearance * s_root * np.maximum(np.minimum(rise["heel"], rise["toe"]), 0.0)
        )
        # faded in over a few frames around each contact, so the IK can land the foot
        fade = max(1, round(params.clearance_fade * fps))
        clearance = lift * (1.0 - P.fade_weights(contact[foot], fade)[1])
        pos[:, k] = P.lift_above_floor(pos[:, k], quat[:, k], sole, g + clearance)
        weights[contact[foot], k] *= params.planted_weight_gain
        resting[k] &= ~P.fade_weights(contact[foot], P.blend_frames(params, fps))[1].astype(bool)
    for k, rest in resting.items():
        if rest.any():
            pos[:, k] = P.hold_resting(pos[:, k], quat[:, k], rest, fps, params)[0]

    feet = [k for k, b in enumerate(bmap.bodies) if b.foot]
    feet_targets = pos[:, feet] + Q.rotate(quat[:, feet], np.broadcast_to(local[feet], (T, 2, 3)))
    toes = np.stack([scaled_track[f"{f}_toe"] for f in FEET], axis=1)  # (T, 2, 3) m, for renders
    source_keypoints = np.concatenate([keypoints, toes], axis=1)
    # where the human's own skeleton is inside a box, the box is not there (support.py)
    support.near &= human_clear(
        support.boxes, source_keypoints, support.margin, support_params.human_inside
    )
    low = _low_fraction(robot, scaled[:, human.index(bmap.root)], low_trunk)
    return IKTargets(
        bodies=tuple(b.robot for b in bmap.bodies),
        pos=pos,
        quat=quat,
        position_weight=weights,
        orientation_weight=_orientation_weights(bmap, low, low_trunk),
        low=low,
        keypoints=keypoints,
        local_points=local,
        contact=contact,
        anchor_state=anchor_state,
        ground=float(ground),
        scales=scales,
        flipped=flipped,
        support=support,
        source_keypoints=source_keypoints,
        source_keypoint_names=tuple(b.robot for b in bmap.bodies) + tuple(f"{f}_toe" for f in FEET),
        mesh_points=_mesh_points(human, bmap, scaled, s_root, feet_targets),
    )
