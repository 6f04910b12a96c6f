"""MuJoCo Warp physics backend: every env a world of one batched model, on one GPU (or Warp's CPU).

Needs the optional extra ``pip install -e ".[gpu]"`` (``mujoco-warp``, ``warp-lang``); nothing
else in the package imports this module unless the warp backend is asked for.

Design (same model and interface as :class:`~stubborn.trainer.physics.cpu.MujocoCpuBackend`):

- One ``mujoco_warp`` model with ``nworld = num_envs``. The fields that domain randomization
  changes, and the constants ``set_const`` derives from them, have one row per world
  (``put_model(batch_sizes=...)``); every other field is shared.
- The simulation state lives in Warp arrays that torch reads and writes in place through
  ``wp.to_torch`` (no copies, no host round trip): qpos, qvel, ctrl, sensordata and the model's
  randomized fields are torch views.
- One policy step = ``decimation`` substeps, each copying its row of the (S, N, J) target buffer
  into ``ctrl`` and calling ``mujoco_warp.step``, then the kinematics of the new state (body
  poses, ``cvel``). This sequence is captured once in a graph and replayed (a CUDA graph on a
  GPU; Warp replays graphs on its CPU device too): a step is hundreds of small kernels, whose
  launch from Python would cost more than their work.
- Body poses/velocities come from ``xpos``/``xquat``/``cvel`` recomputed at the state the step
  ends in (``kinematics``, ``com_pos``, ``com_vel``); MuJoCo's sensors, computed before
  integration, would lag by one substep. Floor contact forces are the same ``contact`` sensors as
  the CPU backend's (net force during the last substep).
- Unlike ``mujoco.rollout`` (which zeroes the warm start at every call), the solver's warm start
  carries over between policy steps; the two agree within the solver's tolerance.
- Diverged worlds (non-finite state, |qvel| > ``max_qvel``, or more contacts / constraint rows than
  ``nconmax`` / ``njmax`` allow, which MuJoCo Warp signals per world and would solve without the
  excess) are rolled back to the step's start state with a cold warm start and reported in
  :attr:`diverged`; the env resets and counts them (its ``/physics/diverged_resets_total`` log).
- Domain randomization writes the batched model fields of the reset worlds in torch, then
  ``mujoco_warp.set_const`` recomputes the mass-dependent constants (all worlds at once, the
  analogue of ``mj_setConst``), also replayed from a graph: it is about a thousand small kernel
  launches (one solve per dof and per body Jacobian row).
- Terrain boxes (``num_boxes``): a fixed pool of box geoms (:mod:`.model`) whose position, half
  sizes and bounding sphere/box are per-world fields, written in torch when a world starts on a
  clip; MuJoCo Warp's broadphase reads those per world (it has no midphase tree to update). A
  world-body geom is static to MuJoCo Warp (its ``geom_xpos`` is computed once, in ``make_data``),
  so the pool's world positions are written into the data too.
- Precision: float32 (Warp), where the CPU backend steps in float64.
"""

from __future__ import annotations

import warnings

import torch

try:
    import mujoco_warp as mjw
    import warp as wp
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        'the warp physics backend needs MuJoCo Warp: pip install -e ".[gpu]" '
        "(mujoco-warp, warp-lang), or train with --backend cpu"
    ) from exc

from ...motionlib.robot import RobotConfig
from ...motionlib.robot.collision import BOX_PARK_Z
from ..torch_math import quat_rotate_inverse
from .backend import PhysicsParams, StoredStateBackend
from .model import (
    add_box_pool,
    add_contact_sensors,
    box_geoms,
    build_training_spec,
    collision_bodies,
)

# Model fields randomized per world, and the set_const outputs that depend on them.
_BATCHED_FIELDS = (
    "geom_friction",
    "actuator_gainprm",
    "actuator_biasprm",
    "dof_armature",
    "body_mass",
    "body_inertia",
    "body_ipos",
    "body_subtreemass",
    "body_invweight0",
    "dof_invweight0",
    "actuator_acc0",
)
_TERRAIN_FIELDS = ("geom_pos", "geom_size", "geom_rbound", "geom_aabb")
"""Also per world when the model has terrain boxes."""


def warp_device(device: torch.device | str) -> str:
    """The Warp device name of a torch device ("cpu", "cuda:0", ...)."""
    device = torch.device(device)
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    if device.type != "cpu":
        raise ValueError(f"MuJoCo Warp runs on cpu or cuda, not {device}")
    return "cpu"


class MujocoWarpBackend(StoredStateBackend):
    """MuJoCo Warp, all envs in one batched model (see the module docstring for the design).

    Args:
        robot: robot configuration (joints, gains, sim dt, decimation).
        num_envs: N = nworld.
        body_names: bodies to read poses/velocities of (B).
        contact_body_names: bodies to read floor contact forces of (C); default every body with
            collision geometry.
        base_body: body that ``base_mass_add`` / ``base_com_add`` act on.
        max_qvel: |qvel| above this (rad/s or m/s) counts as exploded physics.
        device: torch device of the tensors; Warp runs on the same device ("cpu" or "cuda:K").
        nconmax: contacts allocated per world (MuJoCo Warp pools them over all worlds).
        njmax: constraint rows allocated per world (contacts x 4 for pyramidal friction cones,
            plus joint limits).
        graph: replay the substeps and ``set_const`` from captured graphs (False: launch every
            kernel from Python each time; same results).
        num_boxes: terrain boxes per world (P, :meth:`set_boxes`); 0: the floor alone.
    """

    def __init__(
        self,
        robot: RobotConfig,
        num_envs: int,
        body_names: tuple[str, ...] | list[str],
        contact_body_names: tuple[str, ...] | list[str] | None = None,
        base_body: str = "torso_link",
        max_qvel: float = 1000.0,
        device: torch.device | str = "cuda",
        nconmax: int = 48,
        njmax: int = 320,
        graph: bool = True,
        num_boxes: int = 0,
    ):
        self.robot = robot
        self.num_envs = N = num_envs
        self.num_joints = robot.num_joints
        self.device = torch.device(device)
        self.body_names = tuple(body_names)
        self.max_qvel = max_qvel
        self.sim_dt = robot.sim_dt
        wp.config.quiet = True
        wp.init()
        self.wp_device = wp.get_device(warp_device(self.device))
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device(str(self.wp_device))

        spec = build_training_spec(robot)
        probe = spec.compile()
        self.contact_body_names = tuple(contact_body_names or collision_bodies(probe))
        self.link_names = tuple(probe.body(i).name for i in range(1, probe.nbody))
        add_box_pool(spec, num_boxes)
        add_contact_sensors(spec, self.contact_body_names, terrain=num_boxes > 0)
        self.mj_model = mjm = spec.compile()
        names = robot.joint_names
        if [mjm.joint(n).qposadr[0] for n in names] != list(range(7, 7 + len(names))) or [
            mjm.actuator(i).trnid[0] for i in range(mjm.nu)
        ] != [mjm.joint(n).id for n in names]:
            raise ValueError(
                "the MuJoCo model's joint/actuator order differs from the robot configuration"
            )
        self.joint_limits = torch.as_tensor(
            mjm.jnt_range[1:], dtype=torch.float32, device=self.device
        )
        self._body_ids = torch.tensor([mjm.body(b).id for b in self.body_names], device=self.device)
        self._root_ids = torch.as_tensor(mjm.body_rootid, device=self.device)[self._body_ids]
        self._floor = mjm.geom("floor").id
        self._base = mjm.body(base_body).id
        self.num_boxes = num_boxes
        self._boxes = torch.as_tensor(box_geoms(mjm), dtype=torch.long, device=self.device)
        self.box_lo_w = torch.zeros(N, num_boxes, 3, device=self.device)
        self.box_hi_w = torch.zeros(N, num_boxes, 3, device=self.device)
        batched = _BATCHED_FIELDS + (_TERRAIN_FIELDS if num_boxes else ())

        with wp.ScopedDevice(self.wp_device):
            self.model = mjw.put_model(mjm, batch_sizes=dict.fromkeys(batched, N))
            self.data = mjw.make_data(mjm, nworld=N, nconmax=nconmax, njmax=njmax)
        self._stream = self.wp_device.stream if self.wp_device.is_cuda else None
        self._use_graph = graph
        self._graphs: dict[str, object] = {}  # captured work, by name
        self._compiled: set[str] = set()  # work that ran once (its kernels are loaded)

        m, d = self.model, self.data
        m.opt.warn_overflow = 0  # overflowing worlds are flagged as diverged instead of printed
        t = wp.to_torch
        self._qpos, self._qvel = t(d.qpos), t(d.qvel)  # (N, 7 + J), (N, 6 + J) views
        self._warmstart = t(d.qacc_warmstart)
        self._geom_xpos = t(d.geom_xpos)  # (N, ngeom, 3) m
        self._overflow = t(d.overflow)  # (N,) int bitmask of the allocations a world overflowed
        self._xpos, self._xquat = t(d.xpos), t(d.xquat)  # (N, nbody, 3), (N, nbody, 4) wxyz
        self._cvel, self._subtree_com = t(d.cvel), t(d.subtree_com)  # (N, nbody, 6) [ang, lin]
        C = len(self.contact_body_names)
        self._contact = t(d.sensordata).view(N, C, 3)  # only the contact sensors: (N, C, 3) N
        self._start_qpos = torch.empty_like(self._qpos)
        self._start_qvel = torch.empty_like(self._qvel)
        self._targets: torch.Tensor | None = None  # (S, N, nu) rad, read by the substeps
        self._fields = {f: t(getattr(m, f)) for f in batched}  # (N, ...) model views
        self._nominal = {k: v[0].clone() for k, v in self._fields.items()}
        self._diverged = torch.zeros(N, dtype=torch.bool, device=self.device)
        self._run(self._kinematics)
        self._read_bodies()

    # -- Warp launches ---------------------------------------------------------------------------
    def _run(self, fn, *args) -> None:
        """Run Warp work ordered after torch's pending work on the device, and torch after it."""
        if self._stream is None:
            with wp.ScopedDevice(self.wp_device):
                fn(*args)
            return
        torch_stream = wp.stream_from_torch(torch.cuda.current_stream(self.device))
        self._stream.wait_stream(torch_stream)
        with wp.ScopedDevice(self.wp_device):
            fn(*args)
        torch_stream.wait_stream(self._stream)

    def _kinematics(self) -> None:
        """Body poses and spatial velocities at the current qpos/qvel."""
        mjw.kinematics(self.model, self.data)
        mjw.com_pos(self.model, self.data)
        mjw.com_vel(self.model, self.data)

    def _substeps(self, nsub: int) -> None:
        d = self.data
        targets = wp.from_torch(self._targets)
        for s in range(nsub):
            wp.copy(d.ctrl, targets[s])
            mjw.step(self.model, d)
        self._kinematics()

    def _replay(self, name: str, fn, *args) -> None:
        """Run ``fn(*args)``: eagerly the first time (kernels compile and load; no capture then),
        captured on the second call and replayed from then on. ``fn`` must always launch the
        same work on the same arrays."""
        if not self._use_graph or name not in self._compiled:
            fn(*args)
            self._compiled.add(name)
            return
        if name not in self._graphs:
            try:
                with wp.ScopedCapture(device=self.wp_device, stream=self._stream) as capture:
                    fn(*args)
            except RuntimeError as exc:  # e.g. a device without graph-capturable allocation
                warnings.warn(
                    f"MuJoCo Warp backend: {name} cannot be captured in a graph ({exc}); "
                    "launching its kernels one by one",
                    stacklevel=2,
                )
                self._graphs[name] = None
                fn(*args)
                return
            self._graphs[name] = capture.graph
        if self._graphs[name] is None:
            fn(*args)
            return
        wp.capture_launch(self._graphs[name], stream=self._stream)

    # -- reading ---------------------------------------------------------------------------------
    def _read_bodies(self) -> None:
        ids = self._body_ids
        pos = self._xpos.index_select(1, ids)
        cvel = self._cvel.index_select(1, ids)
        ang, lin = cvel[..., :3], cvel[..., 3:]
        # cvel is the spatial velocity at the subtree CoM of the body's root (MuJoCo's
        # convention); move its linear part to the body frame origin: v + w x (p - c).
        lever = pos - self._subtree_com.index_select(1, self._root_ids)
        self._bodies = (
            pos,
            self._xquat.index_select(1, ids),
            lin + torch.cross(ang, lever, dim=-1),
            ang,
        )

    # -- stepping --------------------------------------------------------------------------------
    def step(self, joint_targets: torch.Tensor) -> None:
        N, S, J = joint_targets.shape
        if self._targets is None or self._targets.shape[0] != S:
            self._targets = torch.empty(S, N, J, device=self.device)
            self._graphs.pop("step", None)
        self._targets.copy_(joint_targets.detach().transpose(0, 1))
        self._start_qpos.copy_(self._qpos)
        self._start_qvel.copy_(self._qvel)
        self._overflow.zero_()
        self._run(self._replay, "step", self._substeps, S)
        bad = ~(torch.isfinite(self._qpos).all(dim=1) & torch.isfinite(self._qvel).all(dim=1))
        bad |= self._overflow != 0
        bad |= self._qvel.abs().amax(dim=1).nan_to_num(float("inf")) > self.max_qvel
        self._diverged = bad
        if bool(bad.any()):
            # Roll back so every tensor stays finite until the env resets these worlds.
            rows = bad.unsqueeze(1)
            self._qpos.copy_(torch.where(rows, self._start_qpos, self._qpos))
            self._qvel.copy_(torch.where(rows, self._start_qvel, self._qvel))
            self._warmstart.masked_fill_(rows, 0.0)
            self._contact.masked_fill_(rows.unsqueeze(-1), 0.0)
            self._run(self._replay, "kinematics", self._kinematics)
        self._read_bodies()

    def set_state(self, env_ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        if len(env_ids) == 0:
            return
        env_ids = env_ids.to(self.device)
        self._qpos[env_ids] = qpos.to(self.device, torch.float32)
        self._qvel[env_ids] = qvel.to(self.device, torch.float32)
        self._warmstart[env_ids] = 0.0
        self._contact[env_ids] = 0.0
        self._diverged[env_ids] = False
        self._run(self._replay, "kinematics", self._kinematics)
        self._read_bodies()

    def push(self, env_ids: torch.Tensor, lin_vel_w: torch.Tensor, ang_vel_w: torch.Tensor) -> None:
        if len(env_ids) == 0:
            return
        env_ids = env_ids.to(self.device)
        # MuJoCo's free joint keeps the angular velocity in the root body frame.
        ang_b = quat_rotate_inverse(
            self._qpos[env_ids, 3:7], ang_vel_w.to(self.device, torch.float32)
        )
        self._qvel[env_ids, :3] += lin_vel_w.to(self.device, torch.float32)
        self._qvel[env_ids, 3:6] += ang_b

    def set_params(self, env_ids: torch.Tensor, params: PhysicsParams) -> None:
        if len(env_ids) == 0:
            return
        ids = env_ids.to(self.device)
        p = {k: v.to(self.device, torch.float32) for k, v in vars(params).items()}
        f, nom = self._fields, self._nominal
        f["geom_friction"][ids, self._floor, 0] = p["friction"]
        if self.num_boxes:
            rows, cols = ids[:, None], self._boxes[None, :]
            f["geom_friction"][rows, cols, 0] = p["friction"][:, None]
        kp = nom["actuator_gainprm"][:, 0] * p["kp_scale"]  # (E, nu)
        # Position actuator: force = kp (ctrl - q) - kd qdot.
        f["actuator_gainprm"][ids, :, 0] = kp
        f["actuator_biasprm"][ids, :, 1] = -kp
        f["actuator_biasprm"][ids, :, 2] = nom["actuator_biasprm"][:, 2] * p["kd_scale"]
        f["dof_armature"][ids, 6:] = nom["dof_armature"][6:] * p["armature_scale"]
        scale = p["link_mass_scale"]  # (E, L): bodies 1..nbody-1
        mass = nom["body_mass"][1:] * scale
        inertia = nom["body_inertia"][1:] * scale.unsqueeze(-1)
        b = self._base - 1
        new_base = mass[:, b] + p["base_mass_add"]
        inertia[:, b] *= (new_base / mass[:, b]).unsqueeze(-1)
        mass[:, b] = new_base
        f["body_mass"][ids, 1:] = mass
        f["body_inertia"][ids, 1:] = inertia
        f["body_ipos"][ids, self._base] = nom["body_ipos"][self._base] + p["base_com_add"]
        # Mass and armature enter constants MuJoCo derives at compile time (invweight0, acc0, ...).
        self._run(self._replay, "set_const", mjw.set_const, self.model, self.data)

    def _place_boxes(self, env_ids: torch.Tensor, friction: torch.Tensor | None) -> None:
        lo, hi = self.box_lo_w[env_ids], self.box_hi_w[env_ids]  # (E, P, 3)
        parked = ~(hi > lo).all(-1, keepdim=True)
        park = torch.tensor([0.0, 0.0, BOX_PARK_Z], device=self.device)
        centre = torch.where(parked, park, 0.5 * (hi + lo))
        half = torch.where(parked, 0.01, 0.5 * (hi - lo))
        f, rows, cols = self._fields, env_ids[:, None], self._boxes[None, :]
        f["geom_pos"][rows, cols] = centre
        self._geom_xpos[rows, cols] = centre  # static geoms: kinematics never recomputes these
        f["geom_size"][rows, cols] = half
        # Broadphase bounds: sphere radius and (centre, half sizes) in the geom frame.
        f["geom_rbound"][rows, cols] = half.norm(dim=-1)
        f["geom_aabb"][rows, cols, 0] = 0.0
        f["geom_aabb"][rows, cols, 1] = half
        if friction is not None:
            f["geom_friction"][rows, cols, 0] = friction.to(self.device, torch.float32)
