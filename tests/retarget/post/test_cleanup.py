"""The post-IK cleanup (`retarget/post/cleanup.py`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from stubborn.motionlib.robot import robot_geometry, urdf_collision_model
from stubborn.retarget.post import CleanupParams
from stubborn.retarget.post.cleanup import (
    between_frames,
    enforce_joint_limits,
    keep_self_clearance,
    lift_off_floor,
    limb_groups,
    unfilter_self_contacts,
)
from stubborn.retarget.post.collisions import CollisionScanner
from stubborn.retarget.post.replant import LegReplanter


def test_legs_keep_the_ik_pose_where_the_re_solve_sinks_them_into_another_body():
    """A re-solve that swings the left leg into the right one on frames 40-59 (hip roll -0.5 rad:
    4 cm of overlap) is undone there and faded in and out over the floor-window envelope (the
    re-solve turns the hip by -0.2 rad, clear of the other leg, on frames 20-79); a re-solve that
    moves a leg without contact is kept."""
    robot = robot_geometry()
    names = list(robot.cfg.joint_names)
    roll = robot.joint_qpos[names.index("left_hip_roll_joint")]
    pitch = robot.joint_qpos[names.index("left_hip_pitch_joint")]
    legs = LegReplanter(robot).leg_groups
    reference = np.tile(robot.default_qpos, (100, 1))
    resolved = reference.copy()
    resolved[20:80, roll] = -0.2
    resolved[40:60, roll] = -0.5  # into the other leg
    resolved[85:95, pitch] -= 0.2
    scanner = CollisionScanner(robot, urdf_collision_model(robot.cfg))
    params = CleanupParams()
    out = keep_self_clearance(resolved, reference, legs, scanner, 50.0, params)
    assert scanner(out).self_depth.max() < params.self_tolerance
    np.testing.assert_allclose(out[40:60], reference[40:60])
    r = round(params.floor_window * 50.0)
    kept = np.ones(len(out))  # the share of the re-solve kept, where it turned the hip
    kept[20:80] = out[20:80, roll] / resolved[20:80, roll]
    assert np.all(kept[20 : 40 - 2 * r] == 1.0) and np.all(kept[60 + 2 * r : 80] == 1.0)
    ramp = kept[40 - 2 * r : 40]
    assert np.all(np.diff(ramp) <= 1e-12) and ramp.min() > 0.0 and ramp.max() < 1.0
    np.testing.assert_array_equal(out[85:95], resolved[85:95])  # no contact: the re-solve stays


def test_only_the_leg_in_the_overlap_comes_back():
    """Re-solved legs on frames 40-59: the left hip flexed and rolled in (its hip roll link 9 mm
    into the pelvis), the right hip flexed a little, clear of everything. The left leg comes back
    to the reference there; the right leg, a planted foot's, keeps its re-solve."""
    robot = robot_geometry()
    names = list(robot.cfg.joint_names)
    joint = {n: robot.joint_qpos[names.index(n)] for n in names}
    reference = np.tile(robot.default_qpos, (100, 1))
    resolved = reference.copy()
    resolved[40:60, joint["left_hip_pitch_joint"]] = -2.0
    resolved[40:60, joint["left_hip_roll_joint"]] = -0.3
    resolved[40:60, joint["right_hip_pitch_joint"]] = -0.3
    scanner = CollisionScanner(robot, urdf_collision_model(robot.cfg))
    assert scanner(resolved[40:41]).self_depth[0] > 0.005
    legs = LegReplanter(robot).leg_groups
    (left, _), (right, _) = legs
    assert joint["left_hip_pitch_joint"] in left and joint["right_hip_pitch_joint"] in right
    out = keep_self_clearance(resolved, reference, legs, scanner, 50.0, CleanupParams())
    np.testing.assert_allclose(out[40:60][:, left], reference[40:60][:, left])
    np.testing.assert_array_equal(out[:, right], resolved[:, right])
    assert scanner(out).self_depth.max() < CleanupParams().self_tolerance


def test_where_the_filter_sinks_two_bodies_together_the_ik_pose_comes_back():
    """Filtered poses that swing the left leg into the right one on frames 40-44 (the IK's own
    poses keep them apart, hip roll 0): there the IK's poses come back, faded over the
    floor-window envelope, and the returned overlap depths are those of the returned poses;
    elsewhere the filtered poses stay."""
    robot = robot_geometry()
    names = list(robot.cfg.joint_names)
    roll = robot.joint_qpos[names.index("left_hip_roll_joint")]
    raw = np.tile(robot.default_qpos, (100, 1))
    smoothed = raw.copy()
    smoothed[:, roll] = -0.05  # a filter's small change everywhere
    smoothed[40:45, roll] = -0.5  # into the other leg
    scanner = CollisionScanner(robot, urdf_collision_model(robot.cfg))
    params = CleanupParams()
    out, depth = unfilter_self_contacts(smoothed, raw, scanner, 50.0, params)
    np.testing.assert_allclose(depth, scanner(out).self_depth)
    assert depth.max() < params.self_tolerance
    np.testing.assert_allclose(out[40:45], raw[40:45])
    r = round(params.floor_window * 50.0)
    np.testing.assert_array_equal(out[: 40 - 2 * r], smoothed[: 40 - 2 * r])
    np.testing.assert_array_equal(out[45 + 2 * r :], smoothed[45 + 2 * r :])
    clean = smoothed.copy()
    clean[40:45, roll] = -0.05
    kept, _ = unfilter_self_contacts(clean, raw, scanner, 50.0, params)
    assert kept is clean  # nothing sunk: the filtered poses as they are


def test_between_frames_are_as_many_as_the_largest_step_needs():
    robot = robot_geometry()
    q = np.tile(robot.default_qpos, (4, 1))
    q[1, 10] += 0.05  # below the step: no pose between frames 0 and 1 (nor 1 and 2)
    q[2, 10] += 0.05
    q[3, 12] += 0.35  # 0.35 rad from frame 2: three poses at 1/4, 2/4, 3/4
    poses, seg = between_frames(q, 0.1)
    assert seg.tolist() == [2, 2, 2]
    np.testing.assert_allclose(poses[:, 12], q[2, 12] + 0.35 * np.array([0.25, 0.5, 0.75]))
    np.testing.assert_allclose(poses[:, 3:7], np.tile(q[0, 3:7], (3, 1)))


def test_the_floor_lift_covers_the_poses_between_two_frames():
    """Both legs swung forward (hip pitch 0.5 rad below the default pose's) on one frame and
    back (0.5 above) on the next, the root as low as both frames allow: poses between them are
    below the floor, and the lift with `floor_step` raises both frames so that none is."""
    robot = robot_geometry()
    names = list(robot.cfg.joint_names)
    pitches = robot.joint_qpos[[names.index(f"{s}_hip_pitch_joint") for s in ("left", "right")]]
    q = np.tile(robot.default_qpos, (2, 1))
    q[0, pitches] -= 0.5
    q[1, pitches] += 0.5
    scanner = CollisionScanner(robot, urdf_collision_model(robot.cfg))
    while not scanner(q).floor_depth.any():  # lower the root until a frame touches ...
        q[:, 2] -= 0.002
    q[:, 2] += 0.002  # ... and back to just above
    assert scanner(q).floor_depth.max() == 0.0
    between, _ = between_frames(q, 0.1)  # 9 poses, 0.1 rad apart
    assert len(between) == 9 and scanner(between).floor_depth.max() > 0.02
    frames_only = dataclasses.replace(CleanupParams(), floor_step=0.0)
    assert not lift_off_floor(q, scanner, 30.0, frames_only)[1].any()
    out, lift = lift_off_floor(q, scanner, 30.0, CleanupParams())
    assert lift.min() > 0.02 and scanner(between_frames(out, 0.02)[0]).floor_depth.max() < 2e-3


def test_limb_groups_are_the_g1_legs_waist_and_arms():
    robot = robot_geometry()
    names = robot.cfg.joint_names
    groups = [[names[i] for i in g] for g in limb_groups(robot.model, names)]
    assert sorted(len(g) for g in groups) == [3, 6, 6, 7, 7]
    assert sum(len(g) for g in groups) == len(names)
    waist = next(g for g in groups if len(g) == 3)
    assert all(n.startswith("waist") for n in waist)
    for g in groups:
        sides = {n.split("_")[0] for n in g}
        assert len(sides) == 1  # one limb, one side


def test_a_too_fast_limb_step_is_scaled_as_a_whole_and_ranges_hold():
    """Joints 0-2 are one limb, joint 3 alone: the limb's step, twice its limit on joint 0, is
    halved on all three (its direction kept); joint 3 is clipped; ranges clip first."""
    lo, hi = np.full(4, -1.0), np.full(4, 1.0)
    vmax, fps = np.full(4, 3.0), 30.0  # 0.1 rad per frame
    q = np.zeros((2, 4))
    q[1] = [0.2, 0.1, -0.05, 0.3]
    out = enforce_joint_limits(q, lo, hi, vmax, fps, [np.array([0, 1, 2])])
    np.testing.assert_allclose(out[1], [0.1, 0.05, -0.025, 0.1])
    alone = enforce_joint_limits(q, lo, hi, vmax, fps)
    np.testing.assert_allclose(alone[1], [0.1, 0.1, -0.05, 0.1])  # per joint: the mix
    q[1, 0] = 5.0  # out of range: clipped to 1, then the step limit
    out = enforce_joint_limits(q, lo, hi, vmax, fps, [np.array([0, 1, 2])])
    assert out[1, 0] == 0.1 and np.all(out <= hi) and np.all(out >= lo)
