"""The second `IKSolver`: Pinocchio + placo on the same URDF.

Same tasks as `mink_backend.py` as far as placo allows: a soft frame task per mapped body
(position and orientation weights from the targets, per frame), a soft joints task toward the
default pose (costs per joint where `IKParams.posture_joints` says) and one toward the previous
frame's solution (`IKParams.previous_weight`, off on the first frame), joint limits (the URDF's,
narrowed by `IKParams.upper_ranges`) and joint velocity limits (the robot's times
`speed_fraction`, as in mink). Not available the same way:
self-collision avoidance (placo's needs the URDF collision meshes through hpp-fcl and a pair
file; left to the cleanup's checks here) and the floor constraint on the soles (the cleanup
lifts the robot where needed). First frame iterated to convergence, later frames warm-started
from the previous solution with the root pose extrapolated, `max_iters` QP steps each.

placo resolves the URDF's package:// mesh paths through ROS_PACKAGE_PATH, which is set to
example-robot-data's share folder before placo is imported.
"""

from __future__ import annotations

import os

import numpy as np

from ...motionlib import quat as Q
from ...motionlib.robot import RobotGeometry, example_robot_data_share
from ..mapping import IKTargets
from .base import IKFailed, IKParams, IKSolution, extrapolate_root


def _import_placo():
    share = str(example_robot_data_share().parent)
    paths = os.environ.get("ROS_PACKAGE_PATH", "")
    if share not in paths.split(os.pathsep):
        os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join(p for p in (share, paths) if p)
    import placo

    return placo


class PlacoIK:
    """The placo `IKSolver` (module docstring)."""

    def __init__(
        self, robot: RobotGeometry, body_names: tuple[str, ...], params: IKParams | None = None
    ):
        placo = _import_placo()
        self.robot = robot
        self.params = params if params is not None else IKParams()
        cfg = robot.cfg
        self.wrapper = placo.RobotWrapper(str(cfg.urdf_path), placo.Flags.ignore_collisions)
        names = list(self.wrapper.joint_names())
        if names != list(cfg.joint_names):
            raise ValueError(f"placo's joint order {names} differs from data/g1.toml's")
        for name, limit in zip(cfg.joint_names, cfg.velocity_limit):
            self.wrapper.set_velocity_limit(name, float(params.speed_fraction * limit))
        for name, upper in params.upper_ranges().items():
            lower, urdf_upper = self.wrapper.get_joint_limits(name)
            self.wrapper.set_joint_limits(name, lower, min(urdf_upper, upper))
        self.solver = placo.KinematicsSolver(self.wrapper)
        self.solver.enable_joint_limits(True)
        self.solver.enable_velocity_limits(True)
        self.frame_tasks = []
        for name in body_names:
            task = self.solver.add_frame_task(name, np.eye(4))
            task.configure(name, "soft", 1.0, 1.0)
            self.frame_tasks.append(task)
        self.posture = self.solver.add_joints_task()
        self.posture.set_joints(dict(zip(cfg.joint_names, cfg.default_joint_pos.tolist())))
        self.posture.configure("posture", "soft", params.posture_weight)
        default = dict(zip(cfg.joint_names, cfg.default_joint_pos.tolist()))
        self.posture_joints = []  # a placo joints task has one weight: one task per such joint
        for name, cost in params.posture_joints:
            task = self.solver.add_joints_task()
            task.set_joints({name: default[name]})
            task.configure(f"posture {name}", "soft", cost)
            self.posture_joints.append(task)
        self.previous = self.solver.add_joints_task()
        self.previous.configure("previous", "soft", 0.0)

    def _set_targets(self, targets: IKTargets, t: int) -> None:
        R = Q.to_matrix(targets.quat[t])
        for k, task in enumerate(self.frame_tasks):
            T = np.eye(4)
            T[:3, :3] = R[k]
            T[:3, 3] = targets.pos[t, k]
            task.T_world_frame = T
            task.position().weight = float(targets.position_weight[t, k])
            task.orientation().weight = float(targets.orientation_weight[t, k])

    def _set_q(self, qpos: np.ndarray) -> None:
        q = self.wrapper.state.q
        q[:3] = qpos[:3]
        q[3:7] = Q.wxyz_to_xyzw(qpos[3:7])
        q[7:] = qpos[self.robot.joint_qpos]
        self.wrapper.state.q = q
        self.wrapper.update_kinematics()

    def _get_q(self) -> np.ndarray:
        q = self.wrapper.state.q
        out = self.robot.default_qpos.copy()
        out[:3] = q[:3]
        out[3:7] = Q.normalize(Q.xyzw_to_wxyz(q[3:7]))
        out[self.robot.joint_qpos] = q[7:]
        return out

    def _iterate(self, iters: int, tol: float) -> int:
        for i in range(iters):
            before = self.wrapper.state.q.copy()
            self.solver.solve(True)
            self.wrapper.update_kinematics()
            if np.abs(self.wrapper.state.q - before).max() < tol:
                return i + 1
        return iters

    def solve(self, targets: IKTargets, fps: float) -> IKSolution:
        p = self.params
        T = targets.num_frames
        out = np.empty((T, self.robot.model.nq))
        t = 0
        try:
            self._set_q(self.robot.start_qpos(targets))
            self._set_targets(targets, 0)
            self.solver.dt = p.first_dt
            first_frame_iters = self._iterate(p.first_iters, p.first_tol)
            out[0] = self._get_q()
            self.solver.dt = 1.0 / fps / p.max_iters
            iterations = 0
            # placo weighs the squared error, mink's cost the error itself
            self.previous.configure("previous", "soft", p.previous_weight**2)
            names = self.robot.cfg.joint_names
            for t in range(1, T):
                guess = out[t - 1].copy()
                if t >= 2:
                    guess[:7] = extrapolate_root(out[t - 1], out[t - 2])
                self._set_q(guess)
                self.previous.set_joints(
                    dict(zip(names, out[t - 1, self.robot.joint_qpos].tolist()))
                )
                self._set_targets(targets, t)
                iterations += self._iterate(p.max_iters, p.tol)
                out[t] = self._get_q()
        except Exception as exc:  # a QP failure names the frame it happened on
            raise IKFailed(t, exc) from exc
        finally:
            self.previous.configure("previous", "soft", 0.0)
        return IKSolution(out, first_frame_iters, iterations)
