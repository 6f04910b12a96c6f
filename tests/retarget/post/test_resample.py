"""Resampling to the library rate with the held sole points held (retarget/post/resample.py)."""

from __future__ import annotations

import numpy as np
import pytest

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import BatchedFK, robot_geometry
from stubborn.motionlib.trajectory import RobotTrajectory, resample
from stubborn.retarget.mapping import FLAT, HEEL, NONE
from stubborn.retarget.post import resample_held


@pytest.fixture(scope="module")
def robot():
    return robot_geometry()


@pytest.fixture(scope="module")
def fk(robot):
    return BatchedFK(robot.model, robot.cfg)


def held_point(fk, robot, traj, foot, name):
    """(T, 3) m world position of a foot's sole anchor."""
    sole = robot.soles[foot]
    body = robot.model.body(sole.body).id - 1
    pos, quat = fk(traj.root_pos, traj.root_quat, traj.joint_pos)
    point = np.broadcast_to(sole.anchors[name], (traj.num_frames, 3))
    return pos[:, body] + Q.rotate(quat[:, body], point)


def spin_on_left_toe(robot, fk, fps=30.0, seconds=1.0, rate=8.0):
    """The robot turning about the vertical through its left toe anchor at `rate` rad/s, its
    joints bending a little (a pirouette): the anchor never moves at these frames."""
    T = int(seconds * fps) + 1
    t = np.arange(T) / fps
    joints = np.zeros((T, robot.cfg.num_joints))
    joints[:, :6] = 0.2 * np.sin(3 * t)[:, None]  # left leg
    yaw = rate * t
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=1)
    zero = RobotTrajectory("spin", fps, np.zeros((T, 3)), quat, joints)
    anchor = held_point(fk, robot, zero, "left", "toe")  # at a root in the origin
    root = np.array([0.3, -0.2, 0.0]) - anchor  # the toe anchor on one spot
    return RobotTrajectory("spin", fps, root, quat, joints)


def test_a_held_toe_stays_on_its_spot_between_the_ik_frames(robot, fk):
    traj = spin_on_left_toe(robot, fk)
    T = traj.num_frames
    state = {"left": np.full(T, FLAT), "right": np.full(T, NONE)}
    spot = held_point(fk, robot, traj, "left", "toe")
    assert np.abs(spot - spot[0]).max() < 1e-9

    plain = resample(traj, 50.0)
    moved = np.linalg.norm(held_point(fk, robot, plain, "left", "toe") - spot[0], axis=1)
    assert moved.max() > 2e-3  # the chord of a turn of 0.27 rad per frame about the toe

    held = resample_held(traj, 50.0, state, robot, fk)
    assert held.num_frames == plain.num_frames and held.fps == 50.0
    err = np.linalg.norm(held_point(fk, robot, held, "left", "toe") - spot[0], axis=1)
    assert err.max() < 1e-9
    # only the root's position changes; frames on an IK frame (every 5th at 30 -> 50 Hz) not at all
    np.testing.assert_array_equal(held.joint_pos, plain.joint_pos)
    np.testing.assert_array_equal(held.root_quat, plain.root_quat)
    np.testing.assert_allclose(held.root_pos[::5], traj.root_pos[::3], atol=1e-12)


def test_only_intervals_that_hold_the_same_point_at_both_ends_move(robot, fk):
    traj = spin_on_left_toe(robot, fk)
    T = traj.num_frames
    state = {"left": np.full(T, FLAT), "right": np.full(T, NONE)}
    state["left"][10:] = NONE  # lifted from IK frame 10 on
    state["left"][5] = HEEL  # another held point at frame 5: intervals 4-5 and 5-6 hold none
    plain, held = resample(traj, 50.0), resample_held(traj, 50.0, state, robot, fk)
    s = np.arange(plain.num_frames) / 50.0 * 30.0
    i0 = np.floor(s).astype(int)
    changed = np.abs(held.root_pos - plain.root_pos).max(axis=1) > 1e-12
    expect = (i0 < 9) & (i0 != 4) & (i0 != 5) & (s - i0 > 1e-9)
    np.testing.assert_array_equal(changed, expect)


def test_the_same_rate_returns_the_trajectory(robot, fk):
    traj = spin_on_left_toe(robot, fk)
    state = {"left": np.full(traj.num_frames, FLAT), "right": np.full(traj.num_frames, NONE)}
    assert resample_held(traj, 30.0, state, robot, fk) is traj
