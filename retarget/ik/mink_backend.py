"""Frame-by-frame differential IK with mink (daqp QP solver) on the one G1 model.

Tasks: the poses of all mapped bodies (one BodyPosesTask, `mink_tasks.py`: what one
FrameTask per body would do, about four times cheaper; position/orientation costs from the
targets, per frame), and a posture cost toward the default pose q0 (costs w_j per joint,
`IKParams.posture_weight` and `posture_joints`) plus, from the second frame on, one toward the
previous frame's solution q(t-1):

    sum_j  w_j^2 (q_j - q0_j)^2 + w^2 (q_j - q_j(t-1))^2      (w = `IKParams.previous_weight`)
        = sum_j  c_j^2 (q_j - qbar_j)^2 + const,   c_j^2 = w_j^2 + w^2,
          qbar_j = (w_j^2 q0_j + w^2 q_j(t-1)) / c_j^2

one mink PostureTask with cost c and target qbar, re-targeted every frame (a second task would
cost a second (nv, nv) term in every QP for the same solution). With `IKParams.mesh_weight` > 0,
an interaction mesh over the same bodies' points (`InteractionMeshTask`, `mink_mesh.py`) keeps
their offsets from one another the uniformly scaled human's, so where the G1's proportions keep a
point off its target the pose keeps the human's shape (a hand near a knee stays near it).

It keeps the IK on one branch where the bodies' targets leave joints free: with an arm raised
sideways to the horizontal, the G1's shoulder pitch and yaw axes both lie along the upper arm, so
a pitch turn undone by yaw costs the targets nothing, and without it the QP spends the whole
speed budget on that turn the moment a target leans toward the other branch (shoulder pitch
near -pi, which the arm needs above the 129 deg that shoulder roll reaches). Why not mink's
DampingTask: with one QP step per frame from the previous solution the two are the same cost,
but the posture task keeps penalising the frame's whole motion when `max_iters` > 1, where a
damping task would penalise each iteration's step only. Limits: joint ranges
(ConfigurationLimit; the shoulder pitches' narrowed by `IKParams.upper_ranges`), joint speeds
(VelocityLimit with `speed_fraction` of the robot's limits, split over the iterations of a frame
so a frame-to-frame step never exceeds them; a branch change that needs more speed than that is
spread over more frames), and collision avoidance (`ContactGapLimit`, mink's
CollisionAvoidanceLimit bound on the contacts of one MuJoCo collision call per step,
`mink_limits.py`) on the URDF's own collision geometry (meshes, spheres, cylinders:
`urdf_collision_model`, what an independent mesh check measures; its meshes simplified to
within `IKParams.collision_hull_tolerance`, `hull_collision_model`): every body pair that may
collide (all but a body and its nearest ancestor with collision geometry: wrists against hips,
foot against foot included), and the floor against every robot geom, so no knee, hand or pelvis
is solved into the ground; the clip's support boxes (boxes the human stands on,
`mapping/support.py`) likewise, each on the frames it is near (`BoxLimit`, `mink_boxes.py`), so
no shin or foot is solved into a box.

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

import copy

import mink
import mujoco
import numpy as np

from ...motionlib.robot import (
    RobotGeometry,
    box_pool,
    chain_hinges,
    hull_collision_model,
    robot_geoms,
    urdf_collision_model,
)
from ..mapping import IKTargets
from .base import IKFailed, IKParams, IKSolution, extrapolate_root
from .mink_boxes import BoxLimit
from .mink_limits import ContactGapLimit
from .mink_mesh import InteractionMeshTask
from .mink_rejoin import Rejoin
from .mink_tasks import BodyPosesTask


class MinkIK:
    """The mink `IKSolver` (module docstring)."""

    def __init__(
        self, robot: RobotGeometry, body_names: tuple[str, ...], params: IKParams | None = None
    ):
        self.robot = robot
        self.params = params = params if params is not None else IKParams()
        # The URDF's own collision geometry, what a mesh check measures, its meshes simplified to
        # within `collision_hull_tolerance` (fewer vertices for MuJoCo's distance to walk).
        geometry = (
            hull_collision_model(robot.cfg, params.collision_hull_tolerance)
            if params.collision_hull_tolerance > 0.0
            else urdf_collision_model(robot.cfg)
        )
        model = copy.deepcopy(geometry)
        for name, upper in params.upper_ranges().items():
            j = model.joint(name).id
            model.jnt_range[j, 1] = min(model.jnt_range[j, 1], upper)
        self.configuration = mink.Configuration(model, robot.default_qpos)
        self.bodies = BodyPosesTask(model, body_names)
        posture_cost = np.full(model.nv, params.posture_weight)
        for name, cost in params.posture_joints:
            posture_cost[model.jnt_dofadr[model.joint(name).id]] = cost
        self.posture = mink.PostureTask(model, cost=posture_cost)
        self.posture.set_target(robot.default_qpos)
        # the posture and previous-frame costs as one task (module docstring): the cost c per dof
        # and the previous frame's share w^2 / c^2 of the target, per joint (qpos order)
        self._posture_cost = posture_cost
        self._combined_cost = np.sqrt(posture_cost**2 + params.previous_weight**2)
        hinge_dof = model.jnt_dofadr[[model.joint(n).id for n in robot.cfg.joint_names]]
        self._previous_share = params.previous_weight**2 / np.maximum(
            self._combined_cost[hinge_dof] ** 2, 1e-300
        )  # (J,)
        self.tasks = [self.bodies, self.posture]
        self.mesh = None
        if params.mesh_weight > 0.0:
            self.mesh = InteractionMeshTask(
                model, body_names, params.mesh_sigma, params.mesh_still_joints, params.mesh_huber
            )
            self.tasks.append(self.mesh)
        self.joint_limits = mink.ConfigurationLimit(model)
        speed = params.speed_fraction * robot.cfg.velocity_limit
        self.velocity_limit = mink.VelocityLimit(
            model, dict(zip(robot.cfg.joint_names, speed.tolist()))
        )
        self.limits = [self.joint_limits, self.velocity_limit]
        # The clip's support boxes against every robot geom, on the frames each box is near: pairs
        # of their own (`BoxLimit`), so the pool leaves MuJoCo's collision call below.
        pool = box_pool(model)
        if params.support_boxes > len(pool):
            raise ValueError(
                f"IKParams.support_boxes = {params.support_boxes}: the collision model holds "
                f"{len(pool)} support boxes (motionlib.robot.BOX_POOL); ask for at most that many"
            )
        self.box_limit = None
        if params.support_boxes:
            self.box_limit = BoxLimit(
                model,
                pool[: params.support_boxes],
                robot_geoms(model),
                params.collision_gain,
                params.floor_detect,
                params.support_box_release,
                # on the URDF's meshes where the IK's are simplified (mink_boxes.py)
                (
                    copy.deepcopy(urdf_collision_model(robot.cfg))
                    if params.collision_hull_tolerance > 0.0
                    else None
                ),
            )
        model.geom_contype[pool] = model.geom_conaffinity[pool] = 0
        # One MuJoCo collision call per step on the URDF's geometry: every body pair that may
        # collide (all but a body and its nearest ancestor with geometry, feet included) and the
        # floor against every robot geom, so no knee, hand or pelvis is solved into the ground.
        if not params.collision:  # the floor only: robot geoms then collide with no other
            model.geom_contype[model.geom_bodyid > 0] = 0
        self.collision_limit = ContactGapLimit(
            model,
            gain=params.collision_gain,
            minimum_distance=params.collision_margin,
            detection_distance=params.collision_detect,
            world_detection_distance=params.floor_detect,
        )
        self.limits.append(self.collision_limit)
        if self.box_limit is not None:
            self.limits.append(self.box_limit)
        # The same geometry with no margins, for `_step`: it reports the penetrations only.
        self._mesh = geometry
        self._mesh_data = mujoco.MjData(self._mesh)
        self._hinges = np.stack([_chain_dofs(model, b) for b in range(model.nbody)])
        self.rejoin = (
            Rejoin(model, self.bodies.body_ids, robot.default_qpos, params)
            if params.rejoin
            else None
        )

    def _place_boxes(self, targets: IKTargets, t: int) -> None:
        """The support boxes that constrain frame t into the IK model's pool (the nearest to
        the mapped bodies' targets when there are more than the pool holds)."""
        if self.box_limit is None:
            return
        sup = targets.support
        active = np.flatnonzero(sup.near[t]) if sup is not None else np.zeros(0, int)
        if len(active) > len(self.box_limit.pool):
            centre = targets.pos[t, :, :2].mean(axis=0)
            gap = [
                np.linalg.norm(np.clip(centre, sup.boxes[b].lo, sup.boxes[b].hi) - centre)
                for b in active
            ]
            active = active[np.argsort(gap, kind="stable")[: len(self.box_limit.pool)]]
        solid = [sup.boxes[b].solid(sup.margin, self.params.support_box_depth) for b in active]
        lo = np.array([c[0] for c in solid]).reshape(-1, 3)
        hi = np.array([c[1] for c in solid]).reshape(-1, 3)
        self.box_limit.place(lo, hi, key=tuple(active.tolist()))

    def _set_targets(self, targets: IKTargets, t: int) -> None:
        self.bodies.set_targets(targets.pos[t], targets.quat[t])
        self.bodies.set_costs(targets.position_weight[t], targets.orientation_weight[t])
        if self.mesh is not None:
            # the bodies with a position target (not the torso, whose origin is not the chest), at
            # mesh_weight_upright upright to mesh_weight low (IKParams)
            p, low = self.params, targets.low[t] if targets.low is not None else 1.0
            w = p.mesh_weight_upright + (p.mesh_weight - p.mesh_weight_upright) * low
            weight = w * (targets.position_weight[t] > 0.0)
            self.mesh.set_target(targets.mesh_points[t], weight)

    def _iterate(self, dt: float, iters: int, tol: float, limits) -> int:
        conf = self.configuration
        for i in range(iters):
            try:
                v = mink.solve_ik(
                    conf, self.tasks, dt, "daqp", damping=self.params.damping, limits=limits
                )
            except mink.NoSolutionFound:
                # Pushing every pair out at once can conflict with the joint ranges: this step
                # then keeps the ranges and speeds only, and the next one separates again.
                v = mink.solve_ik(
                    conf,
                    self.tasks,
                    dt,
                    "daqp",
                    damping=self.params.damping,
                    limits=self.limits[:2],
                )
            self._step(v, dt)
            if np.abs(v).max() * dt < tol:
                return i + 1
        return iters

    def _step(self, v: np.ndarray, dt: float) -> None:
        """Integrate the step; where it sinks a self-collision pair into contact (the distance
        constraints are first order: a hand sliding along the curved torso at speed sinks by about
        s^2 / 2r), halve the step of the joints that move that pair, up to `backtracks` times."""
        conf = self.configuration
        if not self.params.collision:
            conf.integrate_inplace(v, dt)
            return
        q0 = conf.q.copy()
        conf.integrate_inplace(v, dt)
        for _ in range(self.params.backtracks):
            hit = self._sinking_dofs()
            if hit is None:
                return
            v = v.copy()
            v[hit] *= 0.5
            conf.update(q0)
            conf.integrate_inplace(v, dt)

    def _sinking_dofs(self) -> np.ndarray | None:
        """Boolean mask (nv,) of the hinges moving the self-collision pairs now in contact, or None:
        one MuJoCo collision call on the mesh model with no margins (penetrations only)."""
        m, d = self._mesh, self._mesh_data
        d.qpos[:] = self.configuration.q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        bodies = m.geom_bodyid[d.contact.geom[: d.ncon]]  # (K, 2)
        inside = d.contact.dist[: d.ncon] < 0.0
        bodies = bodies[inside & ~self.collision_limit.static[bodies].any(axis=1)]
        return self._hinges[bodies].any(axis=(0, 1)) if len(bodies) else None

    def _watch(self, targets: IKTargets, t: int) -> int:
        """After frame t's step: re-seed the limbs `Rejoin` finds off for long, and give the ones
        whose re-seed fits better a goal (mink_rejoin.py). Returns the QP steps taken."""
        data = self.configuration.data
        error = np.linalg.norm(data.xpos[self.bodies.body_ids] - self.bodies.target_pos, axis=1)
        error[targets.position_weight[t] <= 0.0] = 0.0
        if error.max() <= self.params.rejoin_error and not self.rejoin.off.any():
            return 0  # nothing off, nothing was: the common frame, checked in one comparison
        steps = 0
        for limb in self.rejoin.due(t, error):
            goal, n = self._reseed(limb)
            steps += n
            if goal is not None:
                self.rejoin.start(limb, goal, t)
        return steps

    def _limb_cost(self, limb: int) -> float:
        """The body task's cost (sum of squared weighted residuals) of one limb's bodies."""
        residual = (self.bodies.cost * self.bodies.compute_error(self.configuration)).reshape(-1, 6)
        return float(np.sum(residual[self.rejoin.bodies[limb]] ** 2))

    def _reseed(self, limb: int) -> tuple[np.ndarray | None, int]:
        """The limb's joints (qpos) solved for this frame from the best of its seeds, if they fit
        the limb's targets better by `rejoin_gain` on another branch (some joint more than
        `rejoin_branch` away; else None), and the QP steps taken; the
        configuration and the posture task are left as they were."""
        p, conf = self.params, self.configuration
        q = conf.q.copy()
        best = p.rejoin_gain * self._limb_cost(limb)
        adr = self.rejoin.qpos[limb]
        cost, target = self.posture.cost.copy(), self.posture.target_q.copy()
        self.posture.set_cost(self._posture_cost)
        self.posture.set_target(self.robot.default_qpos)
        goal, steps = None, 0
        for values in self.rejoin.seeds[limb]:
            seed = q.copy()
            seed[adr] = values
            conf.update(seed)
            steps += self._iterate(p.first_dt, p.rejoin_iters, p.first_tol, self.limits)
            fit = self._limb_cost(limb)
            # a re-seed near the limb's joints is the same branch: the limb catches up by itself
            far = np.abs(conf.q[adr] - q[adr]).max() > p.rejoin_branch
            if fit < best and far:
                best, goal = fit, conf.q[adr].copy()
        conf.update(q)
        self.posture.set_cost(cost)
        self.posture.set_target(target)
        return goal, steps

    def solve(self, targets: IKTargets, fps: float) -> IKSolution:
        T = targets.num_frames
        p = self.params
        out = np.empty((T, self.robot.model.nq))
        t = 0
        if self.mesh is not None:
            if targets.mesh_points is None:
                raise ValueError(
                    "IKParams.mesh_weight > 0 needs IKTargets.mesh_points (build_targets makes "
                    "them), or set mesh_weight=0"
                )
            self.mesh.set_points(targets.local_points)
        try:
            if self.box_limit is not None:
                self.box_limit.forget()  # a new clip: its boxes are placed afresh
            self._place_boxes(targets, 0)
            self.configuration.update(self.robot.start_qpos(targets))
            self._set_targets(targets, 0)
            # Small speed-limited steps, so that no step jumps a hand through the torso between two
            # linearisations of the collision constraints.
            first_frame_iters = self._iterate(p.first_dt, p.first_iters, p.first_tol, self.limits)
            out[0] = self.configuration.q
            # Each of a frame's iterations may use 1/max_iters of the frame's speed budget.
            dt = 1.0 / fps / p.max_iters
            iterations = 0
            prev = p.previous_weight > 0.0
            if prev:
                self.posture.set_cost(self._combined_cost)
                joints = self.robot.joint_qpos
                q0 = self.robot.default_qpos[joints]
            target = self.robot.default_qpos.copy()
            rejoin = self.rejoin
            if rejoin is not None:
                rejoin.reset(fps)
            pulled = False  # the posture cost holds a limb's rejoin goal (mink_rejoin.py)
            for t in range(1, T):
                guess = out[t - 1].copy()
                if t >= 2:
                    guess[:7] = extrapolate_root(out[t - 1], out[t - 2])
                self._place_boxes(targets, t)
                self.configuration.update(guess)
                if prev:
                    target[joints] = q0 + self._previous_share * (out[t - 1, joints] - q0)
                if rejoin is not None and (pulled or rejoin.active()):
                    if prev:
                        cost = self._combined_cost.copy()
                    else:
                        cost, target[:] = self._posture_cost.copy(), self.robot.default_qpos
                    rejoin.pull(guess, t, target, cost)
                    self.posture.set_cost(cost)
                    pulled = rejoin.active()
                if prev or pulled:
                    self.posture.set_target(target)
                self._set_targets(targets, t)
                iterations += self._iterate(dt, p.max_iters, p.tol, self.limits)
                out[t] = self.configuration.q
                if rejoin is not None:
                    iterations += self._watch(targets, t)
        except Exception as exc:  # a QP failure names the frame it happened on
            raise IKFailed(t, exc) from exc
        finally:
            self.posture.set_cost(self._posture_cost)
            self.posture.set_target(self.robot.default_qpos)
        return IKSolution(out, first_frame_iters, iterations)


def _chain_dofs(model: mujoco.MjModel, body: int) -> np.ndarray:
    """Boolean mask (nv,) of the hinge joints between the root and `body` (the free joint excluded)."""
    mask = np.zeros(model.nv, dtype=bool)
    mask[model.jnt_dofadr[chain_hinges(model, body)]] = True
    return mask
