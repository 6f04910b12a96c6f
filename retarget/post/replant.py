"""Re-solve the legs so every planted foot is back exactly on its held target after filtering.

The whole-body IK plants the feet, but the zero-phase filter that follows (and the root it
smooths) moves them by millimetres near fast contact changes. For each foot in contact this pass
re-solves only that leg's six joints (hip pitch/roll/yaw, knee, ankle pitch/roll) toward the foot's
planted target by damped least squares (a few Gauss-Newton steps from the filtered pose, clipped
to the joint ranges): the held sole point (front or back spheres) on its spot first, the foot
orientation second, so a tilt the ankle cannot reach does not lift the held point. Around each
contact, where the foot targets blend from planted to free (`mapping/planting.py`), each frame's
leg is solved toward its own target and the correction is faded out with the same weights, so
no step appears.

All frames are solved at once: forward kinematics by `BatchedFK`, leg Jacobians from the joint
axes and origins (every G1 joint sits at its body's origin), batched 6x6 solves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...motionlib import quat as Q
from ...motionlib.robot import BatchedFK, RobotGeometry, chain_hinges
from ..mapping import ANCHOR, IKTargets, fade_weights


@dataclass(frozen=True)
class ReplantParams:
    orientation_weight: float = 0.1  # m per rad: a planted foot's position first, its tilt next
    damping: float = 1e-3  # the knee is near straight at landing: the leg Jacobian nearly singular
    max_step: float = 0.2  # rad per joint and Gauss-Newton step
    iterations: int = 3  # Gauss-Newton steps


class LegReplanter:
    def __init__(self, robot: RobotGeometry, params: ReplantParams = ReplantParams()):
        self.robot = robot
        self.params = params
        model = robot.model
        self.fk = BatchedFK(model, robot.cfg)
        names = list(robot.cfg.joint_names)
        self.legs = {}
        for foot, sole in robot.soles.items():
            body = model.body(sole.body).id
            joints = chain_hinges(model, body)
            self.legs[foot] = _Leg(
                body=body - 1,  # BatchedFK's body index (world excluded)
                cols=np.array([names.index(model.joint(j).name) for j in joints]),
                joint_bodies=np.array([model.jnt_bodyid[j] - 1 for j in joints]),
                axes=model.jnt_axis[joints].copy(),
                lo=model.jnt_range[joints, 0].copy(),
                hi=model.jnt_range[joints, 1].copy(),
            )
        self._w = np.array([1.0, 1.0, 1.0, *[params.orientation_weight] * 3])
        self._bodies = np.array([leg.body for leg in self.legs.values()])  # FK of the legs only
        # per leg: the qpos indices of the joints this pass changes and its bodies (nbody,) bool
        # (the leg joints' bodies and what hangs below them)
        self.leg_groups = []
        for leg in self.legs.values():
            bodies = np.zeros(model.nbody, dtype=bool)
            bodies[leg.joint_bodies + 1] = True
            for b in range(1, model.nbody):
                bodies[b] |= bodies[model.body_parentid[b]]
            self.leg_groups.append((robot.joint_qpos[leg.cols], bodies))

    def _goals(self, targets: IKTargets, sel: np.ndarray, active: dict[str, np.ndarray]) -> dict:
        """Per foot, at frames ``sel``: the held sole point in the foot frame (the body origin
        outside contact) (n, 3), its target (n, 3) world, the foot's target orientation (n, 4) and
        the frames to solve (n,) bool."""
        goals = {}
        for foot in self.legs:
            sole = self.robot.soles[foot]
            state = targets.anchor_state[foot][sel]
            local = np.zeros((sel.size, 3))
            for st, name in ANCHOR.items():
                local[state == st] = sole.anchors[name]
            k = targets.bodies.index(sole.body)
            tq = targets.quat[sel, k]
            goals[foot] = (local, targets.pos[sel, k] + Q.rotate(tq, local), tq, active[foot][sel])
        return goals

    def __call__(self, qpos: np.ndarray, targets: IKTargets, blend_frames: int) -> np.ndarray:
        """qpos (T, nq) with each planted foot's leg re-solved; other joints and the root unchanged."""
        adr = self.robot.joint_qpos
        weight = {foot: fade_weights(targets.contact[foot], blend_frames)[1] for foot in self.legs}
        sel = np.flatnonzero(np.logical_or.reduce([w > 0 for w in weight.values()]))
        out = qpos.copy()
        if sel.size == 0:
            return out
        root_pos, root_quat = qpos[sel, :3], qpos[sel, 3:7]
        joints = qpos[sel][:, adr]
        solved = joints.copy()
        goals = self._goals(targets, sel, {foot: w > 0 for foot, w in weight.items()})
        for _ in range(self.params.iterations):
            pos, quat = self.fk(root_pos, root_quat, solved, self._bodies)
            for foot, leg in self.legs.items():
                local, goal_point, goal_quat, active = goals[foot]
                foot_quat = quat[:, leg.body]
                point = pos[:, leg.body] + Q.rotate(foot_quat, local)
                err = np.concatenate(
                    [goal_point - point, Q.log(Q.mul(goal_quat, Q.conj(foot_quat)))], axis=1
                )
                axes = Q.rotate(
                    quat[:, leg.joint_bodies],
                    np.broadcast_to(leg.axes, (len(sel), *leg.axes.shape)),
                )
                J = np.concatenate(
                    [Q.cross(axes, point[:, None] - pos[:, leg.joint_bodies]), axes], axis=2
                )
                J = J.transpose(0, 2, 1) * self._w[None, :, None]  # (N, 6 rows, 6 joints)
                q = solved[:, leg.cols]
                step = self._step(J, err * self._w)
                # a joint at a range bound that the step pushes further: solve again without it,
                # so the other joints make up for it (clipping alone drops that part of the step)
                blocked = ((q <= leg.lo) & (step < 0)) | ((q >= leg.hi) & (step > 0))
                rows = blocked.any(axis=1)
                if rows.any():
                    free = J[rows] * ~blocked[rows, None, :]
                    again = self._step(free, (err * self._w)[rows])
                    step[rows] = np.where(blocked[rows], 0.0, again)
                step *= np.minimum(
                    1.0,
                    self.params.max_step
                    / np.maximum(np.abs(step).max(axis=1, keepdims=True), 1e-12),
                )
                step[~active] = 0.0
                solved[:, leg.cols] = np.clip(solved[:, leg.cols] + step, leg.lo, leg.hi)
        for foot, leg in self.legs.items():
            delta = (solved[:, leg.cols] - joints[:, leg.cols]) * weight[foot][sel, None]
            out[sel[:, None], adr[leg.cols]] += delta
        return out

    def _step(self, J: np.ndarray, err: np.ndarray) -> np.ndarray:
        """Damped least-squares steps (N, n) of the leg joints for weighted Jacobians J (N, 6, n)
        and weighted errors err (N, 6)."""
        JT = J.transpose(0, 2, 1)
        return np.linalg.solve(
            JT @ J + self.params.damping * np.eye(J.shape[2]), JT @ err[..., None]
        )[..., 0]

    def unreached_height(self, qpos: np.ndarray, targets: IKTargets) -> np.ndarray:
        """(T,) m: on each contact frame, how far the held sole point of a planted foot stays above
        its target (the larger of the two feet; 0 off contact). It is left where the leg is at
        full stretch, typically the first frame of a heel strike with the knee straight."""
        contact = {foot: targets.contact[foot] for foot in self.legs}
        sel = np.flatnonzero(np.logical_or.reduce(list(contact.values())))
        out = np.zeros(len(qpos))
        if sel.size == 0:
            return out
        pos, quat = self.fk(
            qpos[sel, :3], qpos[sel, 3:7], qpos[sel][:, self.robot.joint_qpos], self._bodies
        )
        for foot, (local, goal_point, _, active) in self._goals(targets, sel, contact).items():
            body = self.legs[foot].body
            height = pos[:, body, 2] + Q.rotate(quat[:, body], local)[:, 2] - goal_point[:, 2]
            out[sel] = np.maximum(out[sel], np.where(active, height, 0.0))
        return np.maximum(out, 0.0)


@dataclass(frozen=True)
class _Leg:
    """body: foot body (BatchedFK index); cols (6,): leg joints in config order; joint_bodies (6,)
    (BatchedFK indices), axes (6, 3) in their bodies' frames, lo/hi (6,) rad ranges."""

    body: int
    cols: np.ndarray
    joint_bodies: np.ndarray
    axes: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
