"""The solved clip at the library rate, with the held sole points held between the IK's frames.

The IK runs at the source rate (at most `RetargetConfig.max_ik_fps`), the library stores 50 Hz.
Plain resampling (`motionlib.trajectory.resample`: root position and joints linear, root
rotation slerped) moves a planted foot between two frames that both hold it still: the root
goes along the chord of the arc it turns on about the foot, and the joints' linear path is not
the foot's. On the shared LAFAN1 dance the 50 Hz library slid its planted feet 0.71 cm/s where
the IK's own frames slid 0.50 (1.78 vs 0.87 at twice the speed), and put a foot 1 mm into the
floor where the frames had none.

So each library frame j between IK frames i0 and i1 = i0 + 1 (fraction a) is resampled plainly,
then translated by

    d_j = mean_f [ (1 - a) p_f(i0) + a p_f(i1) - p^_f(j) ]

over the feet f that hold the same sole point at both i0 and i1 (`IKTargets.anchor_state`),
with p_f the held point in the world at the IK frames and p^_f at the plain resampled pose:
one held foot stays exactly on its spot (the chord of a point that does not move), two are
corrected on average. Frames on an IK frame (a = 0) are unchanged.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ...motionlib import quat as Q
from ...motionlib.robot import BatchedFK, RobotGeometry
from ...motionlib.trajectory import RobotTrajectory, resample
from ..mapping import ANCHOR


def resample_held(
    traj: RobotTrajectory,
    fps: float,
    anchor_state: dict,
    robot: RobotGeometry,
    fk: BatchedFK,
) -> RobotTrajectory:
    """``traj`` (at the IK's rate) resampled to ``fps`` with the held sole points kept where the
    IK's frames put them (module docstring); anchor_state: foot -> (T,) contacts.NONE / FLAT /
    TOE / HEEL of traj's frames (`IKTargets.anchor_state`)."""
    out = resample(traj, fps)
    if out is traj:
        return traj
    T = traj.num_frames
    s = np.arange(out.num_frames) / fps * traj.fps  # fractional IK frame of every output frame
    i0 = np.minimum(np.floor(s).astype(int), T - 1)  # as `resample`
    i1 = np.minimum(i0 + 1, T - 1)
    a = (s - i0)[:, None]
    src = fk(traj.root_pos, traj.root_quat, traj.joint_pos)
    plain = fk(out.root_pos, out.root_quat, out.joint_pos)
    shift = np.zeros((out.num_frames, 3))
    count = np.zeros(out.num_frames)
    for foot, sole in robot.soles.items():
        body = robot.model.body(sole.body).id - 1  # BatchedFK has no world body
        state = anchor_state[foot][:T]
        for name in sorted(set(ANCHOR.values())):  # each distinct held point once
            held = np.isin(state, [st for st, n in ANCHOR.items() if n == name])
            on = held[i0] & held[i1] & (i1 > i0)  # both ends of the interval hold it
            if not on.any():
                continue
            point = sole.anchors[name]
            p_src = src[0][:, body] + Q.rotate(src[1][:, body], np.broadcast_to(point, (T, 3)))
            p_hat = plain[0][on, body] + Q.rotate(
                plain[1][on, body], np.broadcast_to(point, (int(on.sum()), 3))
            )
            want = (1 - a[on]) * p_src[i0[on]] + a[on] * p_src[i1[on]]  # (n, 3) m, world
            shift[on] += want - p_hat
            count[on] += 1
    moved = count > 0
    root_pos = out.root_pos.copy()
    root_pos[moved] += shift[moved] / count[moved, None]
    return dataclasses.replace(out, root_pos=root_pos)
