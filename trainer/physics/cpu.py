"""MuJoCo on the CPU: :class:`MujocoCpuBackend` (its throughput: ``benchmarks/env_speed.py``;
figures in the README).

- One ``mujoco.rollout.Rollout`` thread pool steps all envs' states for ``decimation`` substeps per
  call, with per-substep controls (position targets), so action delay is a control array, not a loop.
- One MjModel per env carries that env's randomized parameters (rollout takes a list of models);
  the training model (:mod:`.model`) is small enough for thousands of per-env copies.
- Floor contact forces per body come from MuJoCo ``contact`` sensors (reduce = netforce) in the
  rollout's sensordata: no Python loop over envs or contacts.
- Body poses and velocities: MuJoCo computes sensors inside ``mj_step`` *before* integrating, so the
  rollout's sensordata lags the returned state by one substep. Instead, a second rollout of one
  step on a kinematics-only copy of the model (timestep 0, constraints, contacts, actuation and
  gravity disabled: the state is left unchanged) evaluates frame sensors at the exact new state.
  It costs a small fraction of the 4-substep physics and runs on the same threads; a torch port
  of the tree FK cost about twice as much and would run on one core.
- The first substep of every control step starts MuJoCo's solver without a warm start (rollout
  zeroes ``qacc_warmstart`` and cannot return it); the solver converges within its iterations anyway.
- Domain randomization writes the per-env model arrays at reset and calls ``mj_setConst``: the
  only per-env Python work, and only on resets. Terrain boxes (``num_boxes``) are per-env model
  fields too: the pool geoms' position, half sizes and bounding sphere/box, written when an env
  starts on a clip (:mod:`.model`: the world's midphase tree is unbounded so they are seen).
"""

from __future__ import annotations

import copy
import os
from dataclasses import fields

import mujoco
import numpy as np
import torch
from mujoco import rollout

from ...motionlib.robot import RobotConfig
from ...motionlib.robot.collision import place_boxes
from ..torch_math import quat_rotate_inverse
from .backend import PhysicsParams, StoredStateBackend
from .model import (
    add_box_pool,
    add_contact_sensors,
    box_geoms,
    build_training_spec,
    collision_bodies,
    unprune_world,
)

_FRAME_SENSORS = (
    (mujoco.mjtSensor.mjSENS_FRAMEPOS, 3),
    (mujoco.mjtSensor.mjSENS_FRAMEQUAT, 4),
    (mujoco.mjtSensor.mjSENS_FRAMELINVEL, 3),
    (mujoco.mjtSensor.mjSENS_FRAMEANGVEL, 3),
)
_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS.value


class MujocoCpuBackend(StoredStateBackend):
    """MuJoCo on the CPU through ``mujoco.rollout`` (see the module docstring for the design).

    Args:
        robot: robot configuration (joints, gains, sim dt).
        num_envs: N.
        body_names: bodies to read poses/velocities of (B), e.g. the tracked bodies.
        contact_body_names: bodies to read floor contact forces of (C); default every body with
            collision geometry.
        base_body: body that ``base_mass_add`` / ``base_com_add`` act on.
        nthread: rollout threads (1: the calling thread; 0: the cores this process may use).
        max_qvel: |qvel| above this (rad/s or m/s) counts as exploded physics.
        device: where the returned tensors live.
        num_boxes: terrain boxes per env (P, :meth:`set_boxes`); 0: the floor alone.
    """

    def __init__(
        self,
        robot: RobotConfig,
        num_envs: int,
        body_names: tuple[str, ...] | list[str],
        contact_body_names: tuple[str, ...] | list[str] | None = None,
        base_body: str = "torso_link",
        nthread: int = 2,
        max_qvel: float = 1000.0,
        device: torch.device | str = "cpu",
        num_boxes: int = 0,
    ):
        self.robot = robot
        self.num_envs = num_envs
        self.num_joints = robot.num_joints
        self.device = torch.device(device)
        self.body_names = tuple(body_names)
        self.max_qvel = max_qvel
        self.sim_dt = robot.sim_dt

        spec = build_training_spec(robot)
        probe = spec.compile()
        self.contact_body_names = tuple(contact_body_names or collision_bodies(probe))
        self.link_names = tuple(probe.body(i).name for i in range(1, probe.nbody))
        self._check_layout(probe)
        self.joint_limits = torch.as_tensor(
            probe.jnt_range[1:], dtype=torch.float32, device=self.device
        )

        kin_spec = spec.copy()
        for body in self.body_names:
            for kind, _ in _FRAME_SENSORS:
                kin_spec.add_sensor(type=kind, objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=body)
        add_box_pool(spec, num_boxes)
        add_contact_sensors(spec, self.contact_body_names, terrain=num_boxes > 0)
        self.model = spec.compile()
        self.kin_model = kin_spec.compile()
        self.num_boxes = num_boxes
        self._boxes = box_geoms(self.model)
        if num_boxes:
            unprune_world(self.model)  # before the per-env copies, which share it
        self.box_lo_w = torch.zeros(num_envs, num_boxes, 3, device=self.device)
        self.box_hi_w = torch.zeros(num_envs, num_boxes, 3, device=self.device)
        # Kinematics-only pass: dt = 0 leaves the state as it is; disabling the costly stages keeps
        # position/velocity stages (where frame sensors are computed) and skips collision.
        # Euler integration skips implicitfast's extra factorization (40% of this pass).
        self.kin_model.opt.timestep = 0.0
        self.kin_model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
        off = mujoco.mjtDisableBit
        self.kin_model.opt.disableflags |= (
            off.mjDSBL_CONSTRAINT
            | off.mjDSBL_CONTACT
            | off.mjDSBL_ACTUATION
            | off.mjDSBL_GRAVITY
            | off.mjDSBL_SPRING
            | off.mjDSBL_DAMPER
            | off.mjDSBL_EULERDAMP
        )

        self.models = [copy.copy(self.model) for _ in range(num_envs)]
        self._nominal = {
            "gain": self.model.actuator_gainprm[:, 0].copy(),
            "kv": -self.model.actuator_biasprm[:, 2].copy(),
            "armature": self.model.dof_armature[6:].copy(),
            "mass": self.model.body_mass[1:].copy(),
            "inertia": self.model.body_inertia[1:].copy(),
        }
        self._floor = self.model.geom("floor").id
        self._base = self.model.body(base_body).id
        self._base_ipos = self.model.body_ipos[self._base].copy()

        nthread = nthread or available_cores()
        self._pool = rollout.Rollout(nthread=nthread if nthread > 1 else 0)
        self._datas = [mujoco.MjData(self.model) for _ in range(max(nthread, 1))]
        self._kin_datas = [mujoco.MjData(self.kin_model) for _ in range(max(nthread, 1))]
        self._kin_models = [self.kin_model] * num_envs

        nq, nv = self.model.nq, self.model.nv
        self.nstate = mujoco.mj_stateSize(self.model, _STATE)
        # FULLPHYSICS state = [time, qpos, qvel, (act, history, plugin: empty here)].
        self._qpos_cols = slice(1, 1 + nq)
        self._qvel_cols = slice(1 + nq, 1 + nq + nv)
        data = mujoco.MjData(self.model)
        state = np.empty(self.nstate)
        mujoco.mj_getState(self.model, data, state, _STATE)
        self._state = np.tile(state, (num_envs, 1))  # the state every env's next step starts from
        self._kin_out = np.empty((num_envs, 1, self.nstate))
        self._kin_sens = np.empty((num_envs, 1, self.kin_model.nsensordata))
        self._ctrl = self._out_state = self._out_sens = None
        self._contact = torch.zeros(num_envs, len(self.contact_body_names), 3, device=self.device)
        self._diverged = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self._sync_state()
        self._refresh_kinematics(np.arange(num_envs))

    def _check_layout(self, model: mujoco.MjModel) -> None:
        names = self.robot.joint_names
        qadr = [model.joint(n).qposadr[0] for n in names]
        act = [model.actuator(i).trnid[0] for i in range(model.nu)]
        if qadr != list(range(7, 7 + len(names))) or act != [model.joint(n).id for n in names]:
            raise ValueError(
                "the MuJoCo model's joint/actuator order differs from the robot configuration"
            )

    # -- reading ---------------------------------------------------------------------------------
    def _torch(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array).to(self.device, torch.float32)

    def _sync_state(self, env_ids: np.ndarray | None = None) -> None:
        """Mirror the float64 MuJoCo states into the float32 tensors that are read."""
        if env_ids is None:
            self._qpos = self._torch(self._state[:, self._qpos_cols])
            self._qvel = self._torch(self._state[:, self._qvel_cols])
        else:
            idx = torch.as_tensor(env_ids, device=self.device)
            self._qpos[idx] = self._torch(self._state[env_ids, self._qpos_cols])
            self._qvel[idx] = self._torch(self._state[env_ids, self._qvel_cols])

    def _refresh_kinematics(self, env_ids: np.ndarray) -> None:
        """Frame sensors at the current state of ``env_ids`` (one kinematics-only rollout step)."""
        n = len(env_ids)
        if n == self.num_envs:
            state, out, sens = self._state, self._kin_out, self._kin_sens
        else:
            state = np.ascontiguousarray(self._state[env_ids])
            out, sens = np.empty((n, 1, self.nstate)), np.empty((n, 1, self.kin_model.nsensordata))
        self._pool.rollout(
            self._kin_models[:n],
            self._kin_datas,
            state,
            None,
            skip_checks=True,
            nstep=1,
            state=out,
            sensordata=sens,
        )
        # Sensors were added body-major: [pos 3, quat 4, lin vel 3, ang vel 3] per body.
        dims = [dim for _, dim in _FRAME_SENSORS]
        parts = self._torch(sens[:, 0]).view(n, len(self.body_names), sum(dims)).split(dims, dim=-1)
        if n == self.num_envs:
            self._bodies = [p.contiguous() for p in parts]
        else:
            idx = torch.as_tensor(env_ids, device=self.device)
            for mine, new in zip(self._bodies, parts):
                mine[idx] = new

    # -- stepping --------------------------------------------------------------------------------
    def step(self, joint_targets: torch.Tensor) -> None:
        N, S, J = joint_targets.shape
        if self._ctrl is None or self._ctrl.shape[1] != S:
            self._ctrl = np.empty((N, S, self.model.nu))
            self._out_state = np.empty((N, S, self.nstate))
            self._out_sens = np.empty((N, S, self.model.nsensordata))
        self._ctrl[:] = joint_targets.detach().cpu().double().numpy()
        start = self._state
        self._pool.rollout(
            self.models,
            self._datas,
            start,
            self._ctrl,
            skip_checks=True,
            nstep=S,
            state=self._out_state,
            sensordata=self._out_sens,
        )
        end = self._out_state[:, -1]
        # A rollout stops an env at its first MuJoCo warning (e.g. bad qacc) and repeats that state,
        # so its clock falls behind: that, NaN/Inf, or huge velocities mark diverged physics.
        behind = np.abs(end[:, 0] - start[:, 0] - S * self.sim_dt) > 0.5 * self.sim_dt
        bad = behind | ~np.isfinite(end).all(axis=1)
        with np.errstate(invalid="ignore"):
            bad |= np.abs(end[:, self._qvel_cols]).max(axis=1) > self.max_qvel
        if bad.any():
            end[bad] = start[bad]  # roll back: keep every tensor finite until the env resets them
        self._state = end.copy()  # own the state: `end` may be a view of rollout's output buffer
        self._diverged = torch.from_numpy(bad).to(self.device)
        C = len(self.contact_body_names)
        self._contact = self._torch(self._out_sens[:, -1]).view(N, C, 3)
        self._sync_state()
        self._refresh_kinematics(np.arange(N))

    def set_state(self, env_ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        ids = env_ids.cpu().numpy()
        if len(ids) == 0:
            return
        self._state[ids, self._qpos_cols] = qpos.detach().cpu().double().numpy()
        self._state[ids, self._qvel_cols] = qvel.detach().cpu().double().numpy()
        self._contact[env_ids] = 0.0
        self._diverged[env_ids] = False
        self._sync_state(ids)
        self._refresh_kinematics(ids)

    def push(self, env_ids: torch.Tensor, lin_vel_w: torch.Tensor, ang_vel_w: torch.Tensor) -> None:
        ids = env_ids.cpu().numpy()
        if len(ids) == 0:
            return
        root_quat = torch.from_numpy(self._state[ids, 4:8])
        # MuJoCo's free joint keeps the angular velocity in the root body frame.
        ang_b = quat_rotate_inverse(root_quat, ang_vel_w.detach().cpu().double())
        v = self._qvel_cols.start
        self._state[ids, v : v + 3] += lin_vel_w.detach().cpu().double().numpy()
        self._state[ids, v + 3 : v + 6] += ang_b.numpy()
        self._sync_state(ids)

    def set_params(self, env_ids: torch.Tensor, params: PhysicsParams) -> None:
        p = {
            f.name: getattr(params, f.name).detach().cpu().double().numpy() for f in fields(params)
        }
        nom = self._nominal
        for row, i in enumerate(env_ids.cpu().tolist()):
            m = self.models[i]
            m.geom_friction[self._floor, 0] = p["friction"][row]
            m.geom_friction[self._boxes, 0] = p["friction"][row]
            kp = nom["gain"] * p["kp_scale"][row]
            m.actuator_gainprm[:, 0] = kp  # position actuator: force = kp (ctrl - q) - kd qdot
            m.actuator_biasprm[:, 1] = -kp
            m.actuator_biasprm[:, 2] = -nom["kv"] * p["kd_scale"][row]
            m.dof_armature[6:] = nom["armature"] * p["armature_scale"][row]
            mass = nom["mass"] * p["link_mass_scale"][row]
            inertia = nom["inertia"] * p["link_mass_scale"][row][:, None]
            b = self._base - 1
            new_base = mass[b] + p["base_mass_add"][row]
            inertia[b] *= new_base / mass[b]
            mass[b] = new_base
            m.body_mass[1:] = mass
            m.body_inertia[1:] = inertia
            m.body_ipos[self._base] = self._base_ipos + p["base_com_add"][row]
            # Mass and armature enter constants MuJoCo derives at compile time (invweight0, acc0, ...).
            mujoco.mj_setConst(m, self._datas[0])

    def _place_boxes(self, env_ids: torch.Tensor, friction: torch.Tensor | None) -> None:
        lo = self.box_lo_w[env_ids].double().cpu().numpy()  # (E, P, 3)
        hi = self.box_hi_w[env_ids].double().cpu().numpy()
        solid = (hi > lo).all(-1)
        mu = None if friction is None else friction.double().cpu().numpy()
        for row, i in enumerate(env_ids.cpu().tolist()):
            keep = solid[row]
            # the solid boxes fill the pool's first geoms, the rest is parked (order is free)
            place_boxes(self.models[i], self._boxes, lo[row][keep], hi[row][keep])
            if mu is not None:
                self.models[i].geom_friction[self._boxes[: keep.sum()], 0] = mu[row][keep]


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, e.g. a container's or taskset's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
