"""Physics backends of the trainer: a small interface and its MuJoCo CPU implementation.

Everything that crosses :class:`PhysicsBackend` is a torch tensor on the backend's ``device``;
nothing above it (env, rewards, runner) touches a MuJoCo type, so a GPU backend (MuJoCo Warp) can
replace :class:`MujocoCpuBackend` without changing the env.

State layout (MuJoCo's, also MuJoCo Warp's), J = robot joints in ``RobotConfig.joint_names`` order:
    qpos (N, 7 + J) = [root_pos_w (3) m, root_quat_w (4) wxyz, joint_pos (J) rad]
    qvel (N, 6 + J) = [root_lin_vel_w (3) m/s, root_ang_vel_b (3) rad/s (root body frame), joint_vel (J) rad/s]

:class:`MujocoCpuBackend` (its throughput: ``benchmarks/env_speed.py``; figures in the README):

- One ``mujoco.rollout.Rollout`` thread pool steps all envs' states for ``decimation`` substeps per
  call, with per-substep controls (position targets), so action delay is a control array, not a loop.
- One MjModel per env carries that env's randomized parameters (rollout takes a list of models).
  The training model has no visual geoms, meshes or textures: the URDF's collision meshes are
  replaced by the capsules MuJoCo's compiler fits to them (what :func:`build_mj_spec` asks for),
  written out as plain capsules. That shrinks a model copy from tens of MB (the meshes) to tens of
  KB with bit-identical dynamics, so thousands of per-env copies fit in memory.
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
  only per-env Python work, and only on resets.
"""

from __future__ import annotations

import copy
import os
import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass, fields

import mujoco
import numpy as np
import torch
from mujoco import rollout

from ..motionlib.robot import RobotConfig, build_mj_model, build_mj_spec
from .torch_math import quat_rotate_inverse


@dataclass
class PhysicsParams:
    """Randomized physical parameters of E envs (paper Table: domain randomization); J joints, L links.

    All are factors or offsets on the model's nominal values, so :meth:`nominal` is the unrandomized
    robot. ``friction`` is an absolute coefficient.
    """

    friction: torch.Tensor
    """(E,) sliding friction coefficient of every floor contact (MuJoCo has one; see env docs)."""
    kp_scale: torch.Tensor
    """(E, J) factor on each joint's position gain."""
    kd_scale: torch.Tensor
    """(E, J) factor on each joint's damping gain."""
    armature_scale: torch.Tensor
    """(E, J) factor on each joint's armature (reflected rotor inertia)."""
    link_mass_scale: torch.Tensor
    """(E, L) factor on each link's mass (and inertia, same shape and density)."""
    base_mass_add: torch.Tensor
    """(E,) kg added to the base body (inertia scaled by the new/old mass ratio)."""
    base_com_add: torch.Tensor
    """(E, 3) m added to the base body's centre of mass, in the base body frame."""

    @classmethod
    def nominal(
        cls,
        num_envs: int,
        num_joints: int,
        num_links: int,
        friction: float = 1.0,
        device: torch.device | str = "cpu",
    ) -> PhysicsParams:
        ones = lambda *s: torch.ones(*s, device=device)  # noqa: E731
        return cls(
            friction=torch.full((num_envs,), friction, device=device),
            kp_scale=ones(num_envs, num_joints),
            kd_scale=ones(num_envs, num_joints),
            armature_scale=ones(num_envs, num_joints),
            link_mass_scale=ones(num_envs, num_links),
            base_mass_add=torch.zeros(num_envs, device=device),
            base_com_add=torch.zeros(num_envs, 3, device=device),
        )

    def __getitem__(self, idx) -> PhysicsParams:
        return PhysicsParams(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})


class PhysicsBackend(ABC):
    """Batched rigid-body physics of ``num_envs`` copies of the robot on a floor.

    Derived quantities (body poses/velocities, contact forces) are refreshed by :meth:`step` and
    :meth:`set_state`; :meth:`push` changes only the velocities the next step starts from.
    """

    num_envs: int
    num_joints: int
    device: torch.device
    body_names: tuple[str, ...]
    """Bodies whose poses and velocities are read (B)."""
    contact_body_names: tuple[str, ...]
    """Bodies whose floor contact force is read (C)."""
    link_names: tuple[str, ...]
    """Bodies whose masses :class:`PhysicsParams` scales (L)."""
    sim_dt: float
    joint_limits: torch.Tensor
    """(J, 2) rad, lower and upper position limit of each joint."""

    @abstractmethod
    def set_state(self, env_ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        """Reset envs ``env_ids`` (E,) long to qpos (E, 7 + J), qvel (E, 6 + J) (module layout)."""

    @abstractmethod
    def step(self, joint_targets: torch.Tensor) -> None:
        """Take S substeps of sim_dt; ``joint_targets`` (N, S, J) rad is the position target of each."""

    @abstractmethod
    def push(self, env_ids: torch.Tensor, lin_vel_w: torch.Tensor, ang_vel_w: torch.Tensor) -> None:
        """Add (E, 3) m/s and (E, 3) rad/s, world frame, to the root velocity of envs ``env_ids``."""

    @abstractmethod
    def set_params(self, env_ids: torch.Tensor, params: PhysicsParams) -> None:
        """Give envs ``env_ids`` (E,) the randomized parameters ``params`` (E rows)."""

    @property
    @abstractmethod
    def qpos(self) -> torch.Tensor:
        """(N, 7 + J) current positions."""

    @property
    @abstractmethod
    def qvel(self) -> torch.Tensor:
        """(N, 6 + J) current velocities."""

    @property
    @abstractmethod
    def body_pos_w(self) -> torch.Tensor:
        """(N, B, 3) m, body frame origins, world frame."""

    @property
    @abstractmethod
    def body_quat_w(self) -> torch.Tensor:
        """(N, B, 4) wxyz body orientations, world frame."""

    @property
    @abstractmethod
    def body_lin_vel_w(self) -> torch.Tensor:
        """(N, B, 3) m/s, velocity of each body frame origin, world frame."""

    @property
    @abstractmethod
    def body_ang_vel_w(self) -> torch.Tensor:
        """(N, B, 3) rad/s, world frame."""

    @property
    @abstractmethod
    def contact_forces(self) -> torch.Tensor:
        """(N, C, 3) N, net floor contact force on each contact body during the last substep
        (zero right after :meth:`set_state`, before any contact has been solved)."""

    @property
    @abstractmethod
    def diverged(self) -> torch.Tensor:
        """(N,) bool: the last :meth:`step` went non-finite or exploded in these envs. Their state
        was rolled back to the step's start; the caller must :meth:`set_state` them."""


class StoredStateBackend(PhysicsBackend):
    """The read side of :class:`PhysicsBackend` served from tensors that a backend keeps current
    after every ``set_state``/``step``: ``_qpos`` (N, 7 + J), ``_qvel`` (N, 6 + J), ``_bodies`` =
    (pos (N, B, 3), quat (N, B, 4), lin_vel (N, B, 3), ang_vel (N, B, 3)), ``_contact`` (N, C, 3),
    ``_diverged`` (N,). Both MuJoCo backends store their state this way."""

    _qpos: torch.Tensor
    _qvel: torch.Tensor
    _bodies: tuple[torch.Tensor, ...] | list[torch.Tensor]
    _contact: torch.Tensor
    _diverged: torch.Tensor

    @property
    def qpos(self) -> torch.Tensor:
        return self._qpos

    @property
    def qvel(self) -> torch.Tensor:
        return self._qvel

    @property
    def body_pos_w(self) -> torch.Tensor:
        return self._bodies[0]

    @property
    def body_quat_w(self) -> torch.Tensor:
        return self._bodies[1]

    @property
    def body_lin_vel_w(self) -> torch.Tensor:
        return self._bodies[2]

    @property
    def body_ang_vel_w(self) -> torch.Tensor:
        return self._bodies[3]

    @property
    def contact_forces(self) -> torch.Tensor:
        return self._contact

    @property
    def diverged(self) -> torch.Tensor:
        return self._diverged


def build_training_spec(robot: RobotConfig) -> mujoco.MjSpec:
    """The model of :func:`build_mj_spec` without anything that only rendering needs.

    Visual geoms, meshes, textures and materials are removed; each collision geom that the compiler
    fitted to a mesh becomes the same primitive with the fitted size and frame written out. The
    floor gets priority 1 so that its friction alone decides every floor contact (MuJoCo otherwise
    takes the max over the two geoms), which is what friction randomization changes.
    """
    full = build_mj_model(robot)
    spec = build_mj_spec(robot)
    spec.geom("floor").material = ""
    spec.geom("floor").priority = 1
    for mat in list(spec.materials):
        # MjSpec.delete fails on a material that still names textures (mujoco 4.0.1).
        mat.textures = [""] * 10
        spec.delete(mat)
    for tex in list(spec.textures):
        spec.delete(tex)
    for geom in [g for g in spec.geoms if g.contype == 0 and g.conaffinity == 0]:
        spec.delete(geom)
    for geom in spec.geoms:
        if geom.meshname:
            i = full.geom(geom.name).id
            geom.meshname = ""
            geom.type = mujoco.mjtGeom(full.geom_type[i])
            geom.size = full.geom_size[i].copy()
            geom.pos = full.geom_pos[i].copy()
            geom.quat = full.geom_quat[i].copy()
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    return spec


def collision_bodies(model: mujoco.MjModel) -> tuple[str, ...]:
    """Robot bodies that own a collision geom (all of them touch the floor), in body order."""
    ids = np.unique(model.geom_bodyid[(model.geom_contype | model.geom_conaffinity) > 0])
    return tuple(model.body(int(b)).name for b in ids if b != 0)


def add_contact_sensors(spec: mujoco.MjSpec, bodies: tuple[str, ...]) -> None:
    """One MuJoCo ``contact`` sensor per body: net floor contact force (3,) N, world frame."""
    for body in bodies:
        # data = force (bit 1 of "found force torque ..."), reduce = netforce (3), num = 1.
        spec.add_sensor(
            type=mujoco.mjtSensor.mjSENS_CONTACT,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            objname=body,
            reftype=mujoco.mjtObj.mjOBJ_GEOM,
            refname="floor",
            intprm=[2, 3, 1],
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
        add_contact_sensors(spec, self.contact_body_names)
        self.model = spec.compile()
        self.kin_model = kin_spec.compile()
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


BACKENDS = ("auto", "cpu", "warp")


def available_cores() -> int:
    """CPU cores this process may run on (its affinity mask, e.g. a container's or taskset's)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def resolve_backend(name: str, device: torch.device | str) -> str:
    """``cpu`` or ``warp`` for a backend setting; ``auto`` is MuJoCo Warp on a CUDA device (when the
    ``gpu`` extra is installed) and MuJoCo on the CPU otherwise."""
    if name not in BACKENDS:
        raise ValueError(f"physics backend must be one of {', '.join(BACKENDS)}, got {name!r}")
    if name != "auto":
        return name
    if torch.device(device).type != "cuda":
        return "cpu"
    try:
        import mujoco_warp  # noqa: F401
    except ImportError:
        warnings.warn(
            "CUDA device but no MuJoCo Warp: physics runs on the CPU "
            '(pip install -e ".[gpu]" for the GPU backend)',
            stacklevel=2,
        )
        return "cpu"
    return "warp"


def make_backend(
    name: str,
    robot: RobotConfig,
    num_envs: int,
    body_names: tuple[str, ...],
    device: torch.device | str,
    base_body: str = "torso_link",
    max_qvel: float = 1000.0,
    nthread: int = 0,
    nconmax: int = 48,
    njmax: int = 320,
) -> PhysicsBackend:
    """The physics backend ``name`` (see :func:`resolve_backend`) for ``num_envs`` envs.

    ``nthread`` only applies to the CPU backend, ``nconmax`` / ``njmax`` only to MuJoCo Warp."""
    if resolve_backend(name, device) == "cpu":
        return MujocoCpuBackend(
            robot,
            num_envs,
            body_names,
            base_body=base_body,
            nthread=nthread,
            max_qvel=max_qvel,
            device=device,
        )
    from .backend_warp import MujocoWarpBackend

    return MujocoWarpBackend(
        robot,
        num_envs,
        body_names,
        base_body=base_body,
        max_qvel=max_qvel,
        device=device,
        nconmax=nconmax,
        njmax=njmax,
    )


def drop_and_settle(
    backend: PhysicsBackend, qpos: torch.Tensor, clearance: float, steps: int, substeps: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Drop every env's robot from ``qpos`` (N, 7 + J) and let it come to rest: the fallen states
    a recovery test starts from, batched, through the interface only (any backend can do it).

    Each root is first raised so that its lowest body origin (of ``backend.body_names``) sits
    ``clearance`` m above the floor (z = 0), released at rest, then simulated for ``steps`` x
    ``substeps`` substeps with the joints' position targets held at the drop pose (the motors
    keep the pose while the robot lands). Returns the settled qpos (N, 7 + J), qvel (N, 6 + J)
    and a (N,) bool flag of envs whose physics diverged on the way (rolled back by the backend:
    their state is not a settled one). The backend is left in the settled state.
    """
    N = backend.num_envs
    ids = torch.arange(N, device=backend.device)
    qpos = qpos.to(backend.device, torch.float32).clone()
    qvel = torch.zeros(N, qpos.shape[1] - 1, device=backend.device)
    backend.set_state(ids, qpos, qvel)
    qpos[:, 2] += clearance - backend.body_pos_w[..., 2].min(dim=1).values
    backend.set_state(ids, qpos, qvel)
    targets = qpos[:, 7:].unsqueeze(1).expand(N, substeps, qpos.shape[1] - 7).contiguous()
    diverged = torch.zeros(N, dtype=torch.bool, device=backend.device)
    for _ in range(steps):
        backend.step(targets)
        diverged |= backend.diverged
    return backend.qpos.clone(), backend.qvel.clone(), diverged
