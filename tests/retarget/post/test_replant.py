"""The planted legs' re-solve (post/replant.py): a joint held at its range bound does not stop
the other joints of the leg from reaching the planted spot."""

from __future__ import annotations

import numpy as np

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import BatchedFK, robot_geometry
from stubborn.retarget.mapping import IKTargets
from stubborn.retarget.mapping import contacts as C
from stubborn.retarget.post import LegReplanter


def test_a_leg_with_its_hip_roll_at_the_bound_still_reaches_the_spot():
    """The spot is where the left foot's toe point would be with the hip rolled 0.1 rad past its
    bound; from the bound, the step of the hip roll is blocked and the other five joints carry
    the held point there (a clipped step alone leaves it ~6 cm off)."""
    robot = robot_geometry()
    cfg = robot.cfg
    fk = BatchedFK(robot.model, cfg)
    leg = LegReplanter(robot).legs["left"]
    roll = cfg.joint_names.index("left_hip_roll_joint")
    lo = robot.model.jnt_range[robot.model.joint("left_hip_roll_joint").id, 0]
    past = cfg.default_joint_pos.copy()
    past[roll] = lo - 0.1
    root_p, root_q = robot.default_qpos[None, :3], robot.default_qpos[None, 3:7]
    pos, quat = fk(root_p, root_q, past[None])
    foot = robot.soles["left"].body
    b = fk.body_names.index(foot)
    feet = [b, fk.body_names.index(robot.soles["right"].body)]
    toe = robot.soles["left"].anchors["toe"]
    spot = pos[0, b] + Q.rotate(quat[0, b], toe)

    held = IKTargets(
        bodies=(foot, robot.soles["right"].body),
        pos=pos[:, feet],
        quat=quat[:, feet],
        position_weight=np.ones((1, 2)),
        orientation_weight=np.ones((1, 2)),
        keypoints=np.zeros((1, 2, 3)),
        local_points=np.zeros((2, 3)),
        contact={"left": np.ones(1, bool), "right": np.zeros(1, bool)},
        anchor_state={"left": np.full(1, C.FLAT), "right": np.full(1, C.NONE)},
        ground=0.0,
        scales={},
        flipped=[],
    )
    start = robot.default_qpos.copy()
    start[robot.joint_qpos[roll]] = lo
    out = LegReplanter(robot)(start[None], held, 1)
    joints = out[0, robot.joint_qpos]
    assert joints[roll] >= lo - 1e-12  # the range holds
    pos, quat = fk(out[:, :3], out[:, 3:7], joints[None])
    reached = pos[0, b] + Q.rotate(quat[0, b], toe)
    assert np.linalg.norm(reached - spot) < 0.01
    moved = np.abs(joints[leg.cols] - start[robot.joint_qpos][leg.cols])
    assert (moved > 1e-3).sum() >= 3  # the other joints made up for the blocked one
