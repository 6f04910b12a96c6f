"""Round trip: a known G1 motion -> a LAFAN1-layout skeleton on its keypoints -> BVH -> retarget
-> the same G1 motion, and planted feet that stay planted.

The known motion: the G1 in its default pose, pelvis bobbing, swaying and turning over planted
feet (legs solved so the feet do not move), waist and arms moving sinusoidally. The skeleton has
LAFAN1's 22 joints placed on the G1's keypoints (hips at the hip-roll origins, knees, ankles, toes
at the front sole spheres, spine at the torso, shoulders, elbows, wrists), every segment as long as
the G1's (so every scale chain is 1), and joint frames that follow LAFAN1's convention: each mapped
joint's frame is its G1 body's frame times the inverse of the map's orientation offset.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import BatchedFK, robot_geometry
from stubborn.retarget.io import read_motion
from stubborn.retarget.io.bvh import LAFAN1_JOINT_NAMES, Y_UP_TO_Z_UP, write_bvh
from stubborn.retarget.mapping import IKTargets, load_body_map
from stubborn.retarget.mapping import contacts as C
from stubborn.retarget.pipeline import RetargetConfig, Retargeter
from stubborn.retarget.post import LegReplanter
from tests.fixtures.synthetic import lafan1_skeleton

FPS = 30.0
SECONDS = 4.0

# Human joint -> (G1 body whose frame it follows, point: body origin or a point in that frame).
_POINTS = {
    "Hips": ("pelvis", "hips"),
    "LeftUpLeg": ("left_hip_yaw_link", "left_hip_roll_link"),
    "LeftLeg": ("left_knee_link", None),
    "LeftFoot": ("left_ankle_roll_link", None),
    "LeftToe": ("left_ankle_roll_link", "toe"),
    "RightUpLeg": ("right_hip_yaw_link", "right_hip_roll_link"),
    "RightLeg": ("right_knee_link", None),
    "RightFoot": ("right_ankle_roll_link", None),
    "RightToe": ("right_ankle_roll_link", "toe"),
    "Spine": ("torso_link", None),
    "Spine1": ("torso_link", None),
    "Spine2": ("torso_link", None),
    "Neck": ("torso_link", (0.0, 0.0, 0.35)),
    "Head": ("torso_link", (0.0, 0.0, 0.45)),
    "LeftShoulder": ("torso_link", "left_shoulder_pitch_link"),
    "LeftArm": ("left_shoulder_yaw_link", "left_shoulder_roll_link"),
    "LeftForeArm": ("left_elbow_link", None),
    "LeftHand": ("left_wrist_yaw_link", None),
    "RightShoulder": ("torso_link", "right_shoulder_pitch_link"),
    "RightArm": ("right_shoulder_yaw_link", "right_shoulder_roll_link"),
    "RightForeArm": ("right_elbow_link", None),
    "RightHand": ("right_wrist_yaw_link", None),
}
# Joints moved sinusoidally (amplitude rad, frequency Hz); the legs follow the pelvis.
_UPPER = {
    "waist_yaw_joint": (0.3, 0.5),
    "waist_pitch_joint": (0.15, 0.4),
    "left_shoulder_pitch_joint": (0.6, 0.6),
    "right_shoulder_pitch_joint": (0.6, 0.7),
    # shoulder roll small enough that the hands pass the hips without touching them (URDF meshes)
    "left_shoulder_roll_joint": (0.05, 0.5),
    "right_shoulder_roll_joint": (0.05, 0.45),
    "left_elbow_joint": (0.4, 0.8),
    "right_elbow_joint": (0.4, 0.75),
}


def known_g1_motion() -> np.ndarray:
    """qpos (T, 36): pelvis bobbing/swaying/turning over planted feet, upper body sinusoids."""
    robot = robot_geometry()
    cfg = robot.cfg
    t = np.arange(int(SECONDS * FPS)) / FPS
    qpos = np.tile(robot.default_qpos, (len(t), 1))
    qpos[:, 0] += 0.03 * np.sin(2 * np.pi * 0.5 * t)
    qpos[:, 1] += 0.04 * np.sin(2 * np.pi * 0.4 * t)
    qpos[:, 2] += -0.04 + 0.04 * np.cos(2 * np.pi * 0.6 * t)
    qpos[:, 3:7] = Q.from_yaw(0.2 * np.sin(2 * np.pi * 0.3 * t))
    for name, (amp, hz) in _UPPER.items():
        qpos[:, robot.joint_qpos[cfg.joint_names.index(name)]] += amp * np.sin(2 * np.pi * hz * t)
    # Legs: re-solved so that both feet keep their default-pose placement.
    fk = BatchedFK(robot.model, cfg)
    pos, quat = fk(
        robot.default_qpos[None, :3], robot.default_qpos[None, 3:7], cfg.default_joint_pos[None]
    )
    names = fk.body_names
    feet = tuple(robot.soles[f].body for f in ("left", "right"))
    T = len(t)
    held = IKTargets(
        bodies=feet,
        pos=np.stack([np.tile(pos[0, names.index(b)], (T, 1)) for b in feet], axis=1),
        quat=np.stack([np.tile(quat[0, names.index(b)], (T, 1)) for b in feet], axis=1),
        position_weight=np.ones((T, 2)),
        orientation_weight=np.ones((T, 2)),
        keypoints=np.zeros((T, 2, 3)),
        local_points=np.zeros((2, 3)),
        contact={"left": np.ones(T, bool), "right": np.ones(T, bool)},
        anchor_state={"left": np.full(T, C.FLAT), "right": np.full(T, C.FLAT)},
        ground=0.0,
        scales={},
        flipped=[],
    )
    replant = LegReplanter(robot)
    for _ in range(5):
        qpos = replant(qpos, held, 1)
    return qpos


def skeleton_bvh(qpos: np.ndarray, path) -> None:
    """Write the LAFAN1-layout skeleton that rides on the G1 motion qpos (T, 36) as a BVH file."""
    robot = robot_geometry()
    fk = BatchedFK(robot.model, robot.cfg)
    pos, quat = fk(qpos[:, :3], qpos[:, 3:7], qpos[:, robot.joint_qpos])
    index = {n: i for i, n in enumerate(fk.body_names)}
    offsets = {b.robot: b.offset for b in load_body_map("lafan1").bodies}
    trunk_offset = offsets["torso_link"]
    foot_offset = offsets["left_knee_link"]
    toe = robot.soles["left"].anchors["toe"]
    names = list(LAFAN1_JOINT_NAMES)
    T = len(qpos)
    p_h = np.empty((T, len(names), 3))
    q_h = np.empty((T, len(names), 4))
    for j, name in enumerate(names):
        body, point = _POINTS[name]
        bq = quat[:, index[body]]
        if point is None:
            p = pos[:, index[body]]
        elif point == "hips":
            p = 0.5 * (pos[:, index["left_hip_roll_link"]] + pos[:, index["right_hip_roll_link"]])
        elif point == "toe":
            p = pos[:, index[body]] + Q.rotate(bq, np.broadcast_to(toe, (T, 3)))
        elif isinstance(point, str):
            p = pos[:, index[point]]
        else:
            p = pos[:, index[body]] + Q.rotate(bq, np.broadcast_to(np.array(point), (T, 3)))
        p_h[:, j] = p
        offset = offsets.get(body) if name not in ("LeftFoot", "RightFoot") else foot_offset
        if name in ("Spine", "Spine1", "Neck", "Head", "LeftShoulder", "RightShoulder"):
            offset = trunk_offset
        q_h[:, j] = Q.mul(bq, Q.conj(offset))  # R_human = R_robot * offset^-1
    _write(path, names, p_h, q_h)


def _write(path, names, p_h, q_h) -> None:
    """HumanMotion-convention world poses (T, J, 3) m / (T, J, 4) -> LAFAN1 BVH (Y-up cm, ZYX)."""
    skel = lafan1_skeleton()
    C_ = Y_UP_TO_Z_UP
    R_h = (
        Rotation.from_quat(Q.wxyz_to_xyzw(q_h.reshape(-1, 4)))
        .as_matrix()
        .reshape(*q_h.shape[:2], 3, 3)
    )
    R_f = C_.T @ R_h @ C_  # the file's world orientations (Y-up)
    p_f = p_h @ C_ * 100.0  # p_f = C^T p_h, cm
    offsets = np.zeros((len(names), 3))
    columns = [p_f[:, 0]]
    for j, parent in enumerate(skel.parents):
        if parent < 0:
            local = R_f[:, j]
        else:
            rel = np.einsum("tji,tj->ti", R_f[:, parent], p_f[:, j] - p_f[:, parent])
            offsets[j] = rel.mean(
                axis=0
            )  # constant offsets: the G1's relations are rigid or nearly
            local = np.swapaxes(R_f[:, parent], 1, 2) @ R_f[:, j]
        euler = Rotation.from_matrix(local).as_euler("ZYX", degrees=True)
        columns.append(np.unwrap(euler, period=360.0, axis=0))
    offsets[0] = p_f[0, 0]
    write_bvh(
        path,
        names,
        skel.parents,
        offsets,
        skel.channels,
        1.0 / FPS,
        np.concatenate(columns, axis=1),
    )


@pytest.fixture(scope="module")
def roundtrip(tmp_path_factory):
    qpos = known_g1_motion()
    path = tmp_path_factory.mktemp("rt") / "roundtrip.bvh"
    skeleton_bvh(qpos, path)
    # the mapping's round trip: body targets only (the interaction mesh: the test below)
    config = RetargetConfig()
    retargeter = Retargeter(replace(config, ik=replace(config.ik, mesh_weight=0.0)))
    human = read_motion(path, "roundtrip")
    traj, _ = retargeter.retarget(human)
    return qpos, human, traj, retargeter


def test_roundtrip_scales_are_one_and_no_flip(roundtrip):
    _, human, traj, retargeter = roundtrip
    for chain in ("leg", "trunk", "arm"):
        assert traj.quality[f"scale_{chain}"] == pytest.approx(1.0, abs=0.01)
    assert traj.quality["twist_flips"] == 0  # the skeleton follows the real LAFAN1 convention


def test_roundtrip_recovers_the_motion(roundtrip):
    """Tolerance: every joint within 0.06 rad (mean 0.01 rad), root within 1 cm and 1 degree.

    Reached (mink, 1 QP step per frame): joints mean 0.005 rad, max 0.036 rad (knees and ankle
    pitch, where the skeleton's constant bone offsets approximate the G1's ankle linkage); root
    within 4 mm and 0.1 degree; keypoint error 3 mm mean."""
    qpos, _, traj, retargeter = roundtrip
    err = np.abs(traj.joint_pos - qpos[:, retargeter.robot.joint_qpos])
    assert err.mean() < 0.01
    assert err.max() < 0.06
    assert np.abs(traj.root_pos - qpos[:, :3]).max() < 0.01
    angle = np.linalg.norm(Q.log(Q.mul(traj.root_quat, Q.conj(qpos[:, 3:7]))), axis=1)
    assert np.degrees(angle.max()) < 1.0
    assert traj.quality["target_err_mean_mm"] < 10.0


def test_roundtrip_with_the_interaction_mesh(roundtrip):
    """The default IK, interaction mesh on. This skeleton's hand joint is the G1's wrist-yaw
    origin, which the wrist pitch moves: its "forearm" (elbow to hand) bends with the wrist,
    unlike a human's, and the mesh's forearm point (ik/mink_mesh.py: at the wrist roll, and at
    the same fraction of the elbow -> hand segment in the source) is off where the wrists bend.
    Reached: joints mean 0.012 rad, within 0.11 rad outside the wrists (a shoulder pitch), the
    wrists within 0.07; root within 4 mm; keypoints 3.2 mm mean."""
    qpos, human, _, _ = roundtrip
    retargeter = Retargeter()
    traj, _ = retargeter.retarget(human)
    err = np.abs(traj.joint_pos - qpos[:, retargeter.robot.joint_qpos])  # (T, J) rad
    wrist = np.array(["wrist" in n for n in retargeter.robot.cfg.joint_names])
    assert err.mean() < 0.015
    assert err[:, ~wrist].max() < 0.15 and err[:, wrist].max() < 0.1
    assert np.abs(traj.root_pos - qpos[:, :3]).max() < 0.01
    assert traj.quality["target_err_mean_mm"] < 10.0


def test_planted_feet_stay_planted_and_on_the_floor(roundtrip):
    qpos, human, traj, retargeter = roundtrip
    q = traj.quality
    assert q["contact_pct"] > 95.0  # both feet planted all along in the source
    assert q["held_slide_mean_cm_s"] < 3.0 and q["held_slide_p95_cm_s"] < 3.0
    assert q["foot_float_max_mm"] < 5.0
    assert q["floor_penetration_max_mm"] < 1.0
    # Directly: the sole centre of each foot moves less than 3 cm/s and stays within 5 mm of z = 0.
    robot = retargeter.robot
    fk = BatchedFK(robot.model, robot.cfg)
    pos, quat = fk(traj.root_pos, traj.root_quat, traj.joint_pos)
    for foot, sole in robot.soles.items():
        b = fk.body_names.index(sole.body)
        centre = pos[:, b] + Q.rotate(
            quat[:, b], np.broadcast_to(sole.anchors["flat"], pos[:, b].shape)
        )
        speed = np.linalg.norm(np.diff(centre[:, :2], axis=0), axis=1) * FPS
        assert speed.max() < 0.03, foot
        assert np.abs(centre[:, 2] - sole.radius).max() < 0.005, foot


def test_retargeting_is_deterministic(roundtrip, tmp_path):
    qpos, human, traj, retargeter = roundtrip
    again, _ = Retargeter(retargeter.config).retarget(human)
    np.testing.assert_array_equal(again.joint_pos, traj.joint_pos)
    np.testing.assert_array_equal(again.root_pos, traj.root_pos)


def test_ik_limits_hold_on_the_roundtrip(roundtrip):
    _, _, traj, _ = roundtrip
    q = traj.quality
    assert q["joint_limit_violations"] == 0
    assert q["joint_speed_ratio_max"] <= 1.0
    assert q["self_collision_pct"] <= 0.5


def test_self_collision_avoidance_can_be_switched_off(roundtrip):
    _, human, _, retargeter = roundtrip
    config = replace(retargeter.config, ik=replace(retargeter.config.ik, collision=False))
    traj, _ = Retargeter(config).retarget(human)
    assert traj.quality["joint_limit_violations"] == 0
