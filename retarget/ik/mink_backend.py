"""Frame-by-frame differential IK with mink (daqp QP solver) on the one G1 model.

Tasks: the poses of all mapped bodies (one BodyPosesTask, retarget/mink_tasks.py: what one
FrameTask per body would do, about four times cheaper; position/orientation costs from the
targets, per frame) and a PostureTask toward the default pose. Limits: joint ranges
(ConfigurationLimit), joint speeds (VelocityLimit with the robot's limits, split over the
iterations of a frame so a frame-to-frame step never exceeds them), and collision avoidance
(`_GapLimit`, a corrected mink CollisionAvoidanceLimit) on the configured self-collision pairs
(hands/forearms against torso and thighs, knee against knee) and on the foot contact spheres
against the floor, so no foot is solved into the ground.

The model's robot geoms have contype 0 (robot-robot contacts come only from explicit pairs), which
mink's pair filter would read as "never collide": the IK's private model copy sets contype 1 on
them, which changes nothing else since this model is only used for kinematics and distances.

The first frame starts from the default pose placed on the pelvis target and is iterated to
convergence in small speed-limited steps; every later frame starts from the previous solution,
its root pose extrapolated by the last step (a rigid motion of the whole robot, which changes no
self-collision distance; extrapolating the joints too would start arms inside the torso), and
takes `max_iters` QP steps (default 1: the warm start leaves a small correction, and a second
step halves the speed on 30 fps input for millimetres of keypoint error). A step that sinks a
self-collision pair into contact is shortened for the joints moving that pair (`_step`). Task and
limit objects are built once and reused; the output is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import mink
import mujoco
import numpy as np
from mink.limits.collision_avoidance_limit import compute_contact_normal_jacobian
from mink.limits.limit import Constraint

from stubborn.motionlib.model import build_mj_model
from stubborn.retarget.mink_tasks import BodyPosesTask
from stubborn.retarget.robot_model import RobotGeometry
from stubborn.retarget.targets import IKTargets


@dataclass(frozen=True)
class IKParams:
    """Solver settings shared by the IK backends."""

    max_iters: int = 1  # QP steps per frame after the first (see the module docstring)
    first_iters: int = 300  # QP steps allowed for the first frame
    first_dt: float = 0.01  # s of joint-speed budget per first-frame step
    tol: float = 1e-3  # stop a frame's iterations when the step's largest entry is below (rad or m)
    first_tol: float = 1e-6
    posture_weight: float = 0.05  # PostureTask cost per joint
    damping: float = 1e-3  # Levenberg-Marquardt damping of the QP
    collision: bool = True
    collision_margin: float = 0.005  # m, minimum distance kept between paired geoms
    collision_gain: float = 0.5  # fraction of the gap to a collision one step may close
    floor_detect: float = 0.05  # m, sole height below which a foot sphere is kept off the floor
    collision_detect: float = 0.15  # m, distance below which a pair becomes a constraint: more than a
    # hand moves in one step, so that no step crosses a geom between two linearisations


BACKTRACKS = 4  # step halvings allowed when a step sinks a self-collision pair into contact


class _GapLimit(mink.CollisionAvoidanceLimit):
    """Collision avoidance as a velocity damper on the QP step dq: each step may close at most
    `gain` of the gap above the minimum distance, and inside it the step must open the gap by
    `gain` of the shortfall.

    mink 1.3's own bound differs in two ways that matter at our step sizes: it divides the gap by
    dt although the QP variable is a step, not a velocity (a step of 1/60 s may then close 60
    times the gap), and inside the minimum distance it only forbids getting closer, so a pair that
    a linearisation error has pushed into contact is never pushed out and sinks deeper frame after
    frame. The distance rows are mink's (contact-normal Jacobians), with their sign fixed inside a
    penetration, where mink's row is minus the distance gradient.
    """

    def compute_qp_inequalities(self, configuration, dt):
        model, data = self.model, configuration.data
        G = np.zeros((self.max_num_contacts, model.nv))
        h = np.full(self.max_num_contacts, np.inf)
        if self.broadphase and self.max_num_contacts >= self.broadphase_min_pairs:
            indices = self._broadphase_survivors(data)
        else:
            indices = range(self.max_num_contacts)
        for idx in indices:
            g1, g2 = self.geom_id_pairs[idx]
            dist = mujoco.mj_geomDistance(model, data, g1, g2, self.collision_detection_distance, self._fromto)
            if dist >= self.collision_detection_distance - 1e-12:
                continue
            row = compute_contact_normal_jacobian(model, data, g1, g2, self._fromto, self._normal, self._jac1, self._jac2)
            G[idx] = -row if dist >= 0 else row  # -(distance gradient)
            h[idx] = self.gain * (dist - self.minimum_distance_from_collisions)
        return Constraint(G=G, h=h)


class MinkIK:
    """IK of a whole clip: `solve(targets, fps) -> qpos (T, nq)` (MuJoCo layout, wxyz root).

    After a solve, `frame` is the last frame worked on (the failing one if it raised),
    `first_frame_iters` and `iterations` (all later frames) count QP steps.
    """

    def __init__(self, robot: RobotGeometry, body_names: tuple[str, ...], params: IKParams = IKParams()):
        self.robot = robot
        self.params = params
        model = build_mj_model(robot.cfg)
        robot_geoms = model.geom_bodyid > 0
        model.geom_contype[robot_geoms & (model.geom_conaffinity > 0)] = 1
        self.configuration = mink.Configuration(model, robot.default_qpos)
        self.bodies = BodyPosesTask(model, body_names)
        self.posture = mink.PostureTask(model, cost=params.posture_weight)
        self.posture.set_target(robot.default_qpos)
        self.tasks = [self.bodies, self.posture]
        self.joint_limits = mink.ConfigurationLimit(model)
        self.velocity_limit = mink.VelocityLimit(
            model, dict(zip(robot.cfg.joint_names, robot.cfg.velocity_limit.tolist()))
        )
        self.limits = [self.joint_limits, self.velocity_limit]
        # Foot against foot is left to the planted-foot targets: its 16 sphere pairs would cost more
        # than all the others.
        feet = {sole.body for sole in robot.soles.values()}
        pairs = [(list(a), list(b)) for (a, b), names in zip(robot.self_pairs, robot.cfg.self_pairs)
                 if a and b and not set(names) <= feet] if params.collision else []
        self.self_limit = None
        if pairs:
            self.self_limit = _GapLimit(
                model,
                pairs,
                gain=params.collision_gain,
                minimum_distance_from_collisions=params.collision_margin,
                collision_detection_distance=params.collision_detect,
            )
            self.limits.append(self.self_limit)
            self._pair_dofs = [_chain_dofs(model, model.geom_bodyid[g1]) | _chain_dofs(model, model.geom_bodyid[g2])
                               for g1, g2 in self.self_limit.geom_id_pairs]
            self._fromto = np.empty(6)
        floor = [([robot.floor_geom], list(sole.geoms)) for sole in robot.soles.values()]
        self.limits.append(
            _GapLimit(model, floor, gain=params.collision_gain, minimum_distance_from_collisions=0.0,
                      collision_detection_distance=params.floor_detect)
        )

    def _set_targets(self, targets: IKTargets, t: int) -> None:
        self.bodies.set_targets(targets.pos[t], targets.quat[t])
        self.bodies.set_costs(targets.position_weight[t], targets.orientation_weight)

    def _iterate(self, dt: float, iters: int, tol: float, limits) -> int:
        conf = self.configuration
        for i in range(iters):
            try:
                v = mink.solve_ik(conf, self.tasks, dt, "daqp", damping=self.params.damping, limits=limits)
            except mink.NoSolutionFound:
                # Pushing every pair out at once can conflict with the joint ranges: this step
                # then keeps the ranges and speeds only, and the next one separates again.
                v = mink.solve_ik(conf, self.tasks, dt, "daqp", damping=self.params.damping, limits=self.limits[:2])
            self._step(v, dt)
            if np.abs(v).max() * dt < tol:
                return i + 1
        return iters

    def _step(self, v: np.ndarray, dt: float) -> None:
        """Integrate the step; where it sinks a self-collision pair into contact (the distance
        constraints are first order: a hand sliding along the curved torso at speed sinks by about
        s^2 / 2r), halve the step of the joints that move that pair, up to BACKTRACKS times."""
        conf = self.configuration
        if self.self_limit is None:
            conf.integrate_inplace(v, dt)
            return
        q0 = conf.q.copy()
        conf.integrate_inplace(v, dt)
        for _ in range(BACKTRACKS):
            hit = self._sinking_dofs()
            if hit is None:
                return
            v = v.copy()
            v[hit] *= 0.5
            conf.update(q0)
            conf.integrate_inplace(v, dt)

    def _sinking_dofs(self) -> np.ndarray | None:
        """Boolean mask (nv,) of the joints moving the self-collision pairs now in contact, or None."""
        lim, data = self.self_limit, self.configuration.data
        hit = None
        for idx in lim._broadphase_survivors(data):
            g1, g2 = lim.geom_id_pairs[idx]
            if mujoco.mj_geomDistance(lim.model, data, g1, g2, 0.0, self._fromto) < 0.0:
                hit = self._pair_dofs[idx] if hit is None else hit | self._pair_dofs[idx]
        return hit

    def solve(self, targets: IKTargets, fps: float) -> np.ndarray:
        T = targets.num_frames
        p = self.params
        q0 = self.robot.start_qpos(targets)
        self.frame = 0
        self.configuration.update(q0)
        self._set_targets(targets, 0)
        # Small speed-limited steps, so that no step jumps a hand through the torso between two
        # linearisations of the collision constraints.
        self.first_frame_iters = self._iterate(p.first_dt, p.first_iters, p.first_tol, self.limits)

        out = np.empty((T, self.robot.model.nq))
        out[0] = self.configuration.q
        # Each of a frame's iterations may use 1/max_iters of the frame's speed budget.
        dt = 1.0 / fps / p.max_iters
        self.iterations = 0
        for t in range(1, T):
            self.frame = t
            guess = out[t - 1].copy()
            if t >= 2:
                guess[:7] = _extrapolate_root(out[t - 1, :7], out[t - 2, :7])
            self.configuration.update(guess)
            self._set_targets(targets, t)
            self.iterations += self._iterate(dt, p.max_iters, p.tol, self.limits)
            out[t] = self.configuration.q
        return out


def _chain_dofs(model: mujoco.MjModel, body: int) -> np.ndarray:
    """Boolean mask (nv,) of the hinge joints between the root and `body` (the free joint excluded)."""
    mask = np.zeros(model.nv, dtype=bool)
    while body > 0:
        for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                mask[model.jnt_dofadr[j]] = True
        body = model.body_parentid[body]
    return mask


def _extrapolate_root(q1: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """Constant-velocity root pose (7,) from the last two: position 2 p1 - p0, rotation on SO(3)."""
    g = 2.0 * q1 - q0
    step = np.empty(4)
    mujoco.mju_negQuat(step, q0[3:7])
    mujoco.mju_mulQuat(step, q1[3:7], step)
    mujoco.mju_mulQuat(g[3:7], step, q1[3:7])
    mujoco.mju_normalize4(g[3:7])
    return g
