"""The per-limb watch and goals of the IK's rejoin (`retarget/ik/mink_rejoin.py`)."""

from __future__ import annotations

import dataclasses

import numpy as np

from stubborn.motionlib.robot import robot_geometry
from stubborn.retarget.ik import IKParams
from stubborn.retarget.ik.mink_rejoin import Rejoin

BODIES = ("pelvis", "left_knee_link", "left_elbow_link", "left_wrist_yaw_link", "right_elbow_link")


def _rejoin() -> tuple[Rejoin, object]:
    robot = robot_geometry()
    model = robot.model
    ids = np.array([model.body(b).id for b in BODIES])
    params = dataclasses.replace(IKParams(), rejoin_legs=True)
    return Rejoin(model, ids, robot.default_qpos, params), robot


def test_limbs_their_bodies_and_seeds():
    rejoin, robot = _rejoin()
    model = robot.model
    names = [[model.joint(int(j)).name for j in joints] for joints in rejoin.joints]
    assert names[0][0] == "left_shoulder_pitch_joint" and names[0][-1] == "left_wrist_yaw_joint"
    assert names[2][0] == "left_hip_pitch_joint" and len(names[2]) == 6
    assert not any("waist" in n for limb in names for n in limb)  # the trunk is no limb's
    # the left arm moves the left elbow and wrist, the left leg its knee; the pelvis is none's
    assert [b.tolist() for b in rejoin.bodies] == [[2, 3], [4], [1], []]
    # arms: the default pose and the arm raised forward; a leg has no shoulder: one seed
    assert len(rejoin.seeds[0]) == 2 and len(rejoin.seeds[2]) == 1
    pitch = names[0].index("left_shoulder_pitch_joint")
    default = robot.default_qpos[rejoin.qpos[0]]
    np.testing.assert_array_equal(rejoin.seeds[0][0], default)
    assert rejoin.seeds[0][1][pitch] == -2.8
    np.testing.assert_array_equal(np.delete(rejoin.seeds[0][1], pitch), np.delete(default, pitch))


def test_the_legs_are_left_out_by_default():
    robot = robot_geometry()
    ids = np.array([robot.model.body(b).id for b in BODIES])
    assert len(Rejoin(robot.model, ids, robot.default_qpos, IKParams()).joints) == 2


def test_a_limb_off_for_long_is_due_once_per_retry_and_pulled_until_reached():
    rejoin, robot = _rejoin()
    p = IKParams()
    fps = 30.0
    rejoin.reset(fps)
    after, retry = round(p.rejoin_after * fps), round(p.rejoin_retry * fps)
    error = np.zeros(len(BODIES))
    error[3] = p.rejoin_error + 0.1  # the left wrist far off its target
    due = [t for t in range(after + 2 * retry - 2) if rejoin.due(t, error)]
    assert due == [after - 1, after - 1 + retry]  # due after `after` frames off, then each retry
    error[3] = p.rejoin_error - 0.01  # back within reach: the count starts again
    assert not rejoin.due(100, error) and rejoin.off[0] == 0

    goal = np.full(len(rejoin.qpos[0]), 0.3)
    rejoin.start(0, goal, 200)
    q = robot.default_qpos.copy()
    target, cost = q.copy(), np.zeros(robot.model.nv)
    rejoin.pull(q, 201, target, cost)
    np.testing.assert_array_equal(target[rejoin.qpos[0]], goal)
    assert (
        np.all(cost[rejoin.dofs[0]] == p.rejoin_weight) and cost.sum() == cost[rejoin.dofs[0]].sum()
    )
    q[rejoin.qpos[0]] = goal - 0.5 * p.rejoin_reach  # reached: the goal is dropped
    rejoin.pull(q, 202, target, cost)
    assert not rejoin.active()
