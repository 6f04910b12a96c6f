"""Floor contact by any body, feet planted only on their soles, swing feet that clear the floor."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import robot_geometry
from stubborn.retarget.io import read_motion, to_human_motion
from stubborn.retarget.mapping import ContactParams, build_targets, load_body_map
from stubborn.retarget.mapping import contacts as C
from stubborn.retarget.mapping import planting as P
from tests.fixtures.real_clips import lafan1_folder
from tests.fixtures.synthetic import make_lafan1_walk


def test_resting_segment_is_held_where_it_came_to_rest():
    fps, T = 30.0, 60
    pos = np.zeros((T, 3))
    pos[:, 0] = np.linspace(0.0, 0.1, T)  # a knee creeping forward at 5 cm/s on the floor
    rest = np.zeros(T, bool)
    rest[20:40] = True
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    out = P.hold_resting(pos, quat, rest, fps, ContactParams())[0]
    np.testing.assert_allclose(out[20:40, 0], pos[20, 0])  # held
    np.testing.assert_allclose(out[:10], pos[:10])  # untouched far from the segment
    # blended in and out: the body catches up with the source over the blend frames, no jump
    assert np.abs(np.diff(out[:, 0])).max() < 0.01


def test_foot_on_its_toes_holds_its_whole_pose():
    # a foot pivoting on its toes (yaw turning, origin swinging about the toe) is held still
    fps, T = 30.0, 60
    yaw = np.linspace(0.0, 0.6, T)
    quat = Q.from_yaw(yaw)
    pos = Q.rotate(quat, np.broadcast_to([-0.12, 0.0, 0.1], (T, 3)))
    rest = np.zeros(T, bool)
    rest[20:40] = True
    out_p, out_q = P.hold_resting(pos, quat, rest, fps, ContactParams(), whole_pose=True)
    np.testing.assert_allclose(out_p[20:40], np.broadcast_to(pos[20], (20, 3)))
    np.testing.assert_allclose(np.abs(out_q[20:40] @ quat[20]), 1.0, atol=1e-9)
    np.testing.assert_allclose(out_q[:10], quat[:10])  # untouched far from the segment
    assert np.abs(np.diff(out_p, axis=0)).max() < 0.01  # blended, no jump


def test_resting_detection_uses_its_own_thresholds():
    params = ContactParams()
    height = np.array([0.3, 0.10, 0.13, 0.14, 0.2, 0.13, 0.10])
    speed = np.full(7, 0.1)
    # a knee 10-14 cm above the floor rests (a foot joint would not: above 3 cm)
    assert C.detect(height, speed, params, resting=True).tolist() == [
        False,
        True,
        True,
        True,
        False,
        False,
        True,
    ]
    assert not C.detect(height, speed, params).any()
    assert not C.detect(np.zeros(3), np.full(3, 1.0), params, resting=True).any()  # sliding


def test_sole_down_tells_a_standing_foot_from_one_on_its_instep():
    flat = np.array([[1.0, 0.0, 0.0, 0.0]])
    pitched = Q.from_matrix(np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]]))[
        None
    ]  # 180 deg
    tilted = np.array([[np.cos(0.3), 0.0, np.sin(0.3), 0.0]])  # 34 deg toe-down: still on the sole
    got = P.sole_down(np.concatenate([flat, pitched, tilted]), ContactParams())
    assert got.tolist() == [True, False, True]


def test_swing_foot_targets_clear_the_floor_as_high_as_the_scaled_human_foot():
    human = to_human_motion(make_lafan1_walk(4.0, 30.0, seed=3), name="walk")
    bmap, robot, params = load_body_map("lafan1"), robot_geometry(), ContactParams()
    targets = build_targets(human, bmap, robot, params)
    s = targets.scales[bmap.root_chain.name]
    for foot in ("left", "right"):
        k = targets.bodies.index(robot.soles[foot].body)
        sole = robot.soles[foot]
        heel = human.joint_pos_w[:, human.index(bmap.contact[f"{foot}_heel"]), 2]
        toe = human.joint_pos_w[:, human.index(bmap.contact[f"{foot}_toe"]), 2]
        swing = ~P.fade_weights(targets.contact[foot], 2)[1].astype(bool)
        assert swing.sum() > 20
        lowest = (
            np.min(
                [
                    Q.rotate(targets.quat[:, k], np.broadcast_to(c, (len(heel), 3)))[:, 2]
                    for c in sole.centres
                ],
                axis=0,
            )
            + targets.pos[:, k, 2]
            - sole.radius
        )
        # the human rises: above each joint's lowest height over the clip (its planted height or
        # higher), so this bound is looser than the one the targets use
        rise = np.minimum(heel - heel.min(), toe - toe.min())
        assert np.all(lowest[swing] >= params.swing_clearance * s * rise[swing] - 0.01)
        assert lowest[swing].max() > 0.03  # the swing foot does lift


@pytest.mark.skipif(
    lafan1_folder() is None, reason="real LAFAN1 clips (../shared/lafan1) not present"
)
def test_kneeling_on_real_mocap_meets_the_targets():
    """Ten seconds of ground1_subject4 (getting down, kneeling, on all fours): the issue's targets."""
    from dataclasses import replace

    from stubborn.retarget.pipeline import Retargeter

    human = read_motion(lafan1_folder() / "ground1_subject4.bvh", "ground1_subject4")
    sl = slice(270, 570)
    human = replace(human, joint_pos_w=human.joint_pos_w[sl], joint_quat_w=human.joint_quat_w[sl])
    q = Retargeter().retarget(human)[0].quality
    assert q["low_pct"] > 50  # the slice is mostly on the floor
    assert q["keypoint_err_mean_mm"] <= 65.0 and q["keypoint_err_p95_mm"] <= 130.0
    assert q["floor_penetration_max_mm"] <= 5.0
    assert q["self_collision_pct"] <= 2.0


def _pivoting_on_toes(seconds: float = 4.0, fps: float = 30.0):
    """The synthetic walk frozen after 1 s, the left foot then on its toes (ankle 18 cm above the
    toe joint) turning slowly about the still toe joint, as a crouching actor's foot does."""
    human = to_human_motion(make_lafan1_walk(seconds, fps, seed=1), name="toes")
    pos, quat = human.joint_pos_w.copy(), human.joint_quat_w.copy()
    t0 = int(fps)
    pos[t0:], quat[t0:] = pos[t0], quat[t0]
    toe_j, ankle_j = human.index("LeftToe"), human.index("LeftFoot")
    n = len(pos) - t0
    turn = Q.from_yaw(np.linspace(0.0, 0.5, n))  # 0.17 rad/s: the ankle moves ~3 cm/s
    toe = pos[t0, toe_j].copy()
    toe[2] = pos[:, toe_j, 2].min()
    pos[t0:, toe_j] = toe
    flat = Q.from_yaw(Q.yaw(quat[t0, toe_j]))  # the toe segment flat on the floor (x forward)
    back = Q.rotate(flat, np.array([-0.14, 0.0, 0.0])) + np.array([0.0, 0.0, 0.18])
    pos[t0:, ankle_j] = toe + Q.rotate(turn, np.broadcast_to(back, (n, 3)))
    quat[t0:, toe_j] = Q.mul(turn, np.broadcast_to(flat, (n, 4)))
    return dataclasses.replace(human, joint_pos_w=pos, joint_quat_w=quat), t0


def test_foot_on_its_toes_target_stays_still_while_the_human_toe_is_still():
    human, t0 = _pivoting_on_toes()
    bmap, robot = load_body_map("lafan1"), robot_geometry()
    k = [b.foot for b in bmap.bodies].index("left")
    on_toes = build_targets(human, bmap, robot).anchor_state["left"] == C.TOE
    held = np.flatnonzero(on_toes[t0:]) + t0
    assert len(held) > 80  # planted on its toes for the pivoting seconds
    held = held[held > t0 + 2]  # after the jump from the walk into the pivot (ankle speed)

    def drift(params):  # how far the foot target moves (m) and turns (1 - |cos|) while held
        targets = build_targets(human, bmap, robot, params)
        moved = np.linalg.norm(targets.pos[held, k] - targets.pos[held[0], k], axis=-1).max()
        return moved, 1.0 - np.abs(targets.quat[held, k] @ targets.quat[held[0], k]).min()

    moved, turned = drift(ContactParams())
    assert moved < 1e-9 and turned < 1e-9
    # off, the target pivots about the held toe point with the human foot: the robot foot slides
    assert drift(ContactParams(toe_hold_speed=0.0, hold_heading=False))[0] > 0.01


def test_a_flat_foot_keeps_the_heading_it_landed_with():
    """A planted flat foot whose human foot turns 0.3 rad about the vertical (a pivot slower than
    the contact speeds): the target keeps the landing heading and its whole sole stays put; with
    hold_heading off it turns about the held toe point and the heel sweeps across the floor."""
    robot = robot_geometry()
    sole = robot.soles["left"]
    T = 40
    yaw = np.linspace(0.0, 0.3, T)
    quat = Q.from_yaw(yaw)
    pos = np.zeros((T, 3))
    pos[:, 2] = sole.radius - sole.anchors["toe"][2]  # flat on the floor
    state = np.full(T, C.FLAT)
    params = ContactParams()
    out_p, out_q = P.plant_foot(pos, quat, state, sole, 30.0, params)
    heel = out_p + Q.rotate(out_q, np.broadcast_to(sole.anchors["heel"], (T, 3)))
    np.testing.assert_allclose(Q.yaw(out_q), 0.0, atol=1e-12)
    assert np.ptp(heel[:, :2], axis=0).max() < 1e-9
    free_p, free_q = P.plant_foot(
        pos, quat, state, sole, 30.0, dataclasses.replace(params, hold_heading=False)
    )
    np.testing.assert_allclose(Q.yaw(free_q), yaw, atol=1e-9)
    heel = free_p + Q.rotate(free_q, np.broadcast_to(sole.anchors["heel"], (T, 3)))
    assert np.linalg.norm(heel[-1, :2] - heel[0, :2]) > 0.03


def test_a_fast_landing_foot_arrives_over_its_spot_before_it_sets_down():
    """The human foot sweeps 0.12 m per frame (3.6 m/s) until the frame it lands on, 8 cm above
    the floor before: in the blend frames before the contact the target moves onto the spot in
    x, y (its distance to the spot shrinks by the fade weight), while its height follows the
    human's shifted as before; off (land_over_spot False), the target sweeps in with the human."""
    robot = robot_geometry()
    sole = robot.soles["left"]
    T, s = 20, 12
    flat = sole.radius - sole.anchors["toe"][2]
    pos = np.zeros((T, 3))
    pos[:s, 0] = 0.12 * (np.arange(s) - s)
    pos[:, 2] = flat
    pos[:s, 2] += 0.08
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    state = np.where(np.arange(T) >= s, C.FLAT, C.NONE)
    params = ContactParams()
    frames = P.blend_frames(params, 30.0)
    on_p, _ = P.plant_foot(pos, quat, state, sole, 30.0, params)
    off_p, _ = P.plant_foot(
        pos, quat, state, sole, 30.0, dataclasses.replace(params, land_over_spot=False)
    )
    spot = on_p[s]
    for k in range(1, frames + 1):
        w = 1.0 - k / (frames + 1)
        raw = np.linalg.norm(pos[s - k, :2] - spot[:2])
        np.testing.assert_allclose(np.linalg.norm(on_p[s - k, :2] - spot[:2]), (1 - w) * raw)
        assert np.linalg.norm(off_p[s - k, :2] - spot[:2]) > 0.9 * raw  # the human's sweep
        assert on_p[s - k, 2] == pytest.approx(off_p[s - k, 2])  # the height is unchanged
    np.testing.assert_allclose(on_p[: s - frames], pos[: s - frames])  # before the fade: raw
