"""Sim-to-sim: run an exported ONNX policy the way a deployment stack does, in plain MuJoCo.

Nothing comes from the checkpoint or the training configuration. The robot is the G1 of
:func:`stubborn.motionlib.robot.build_mj_model` (one ``MjData``, ``mj_step``); everything about
the policy is read from the ONNX file's metadata (:mod:`stubborn.trainer.rl.export`):

    joint_names          which MuJoCo joint/actuator each action and joint observation column is
    joint_stiffness/damping   PD gains written into the position actuators
    default_joint_pos, action_scale, action_offset   target = default_joint_pos + action_scale *
                         action, or (offset "reference") reference joint_pos of the next frame +
                         action_scale * action
    policy_dt            control period; physics substeps = policy_dt / the model's timestep
    terrain, terrain_box_margin   "library": each clip's support boxes (``clips/support``, footprint
                         less the margin) stand on the floor as box geoms, as in training
    observation_names/dims   the actor's terms and their order (trainer.env.observations)
    body_names, anchor_body_name, root_body_name   the tracked bodies, anchor and root

Protocol and metrics are :mod:`stubborn.trainer.eval.rollout`'s: each clip starts exactly in the
reference state of its first frame, the policy's deterministic action is held for one control
period, the robot is compared with reference frame k after step k = 1 .. T-1, nominal physics, no
noise, no termination; MPBPE, MPJPE, MPJVE, Delta-acc and the root-height success rule as
defined there. The differences to ``stubborn eval`` are those of a deployment: the policy runs
through onnxruntime (the normalizer folded in) and the physics in ``mj_step`` rather than the
trainer's batched backend (which starts each control step's solver cold), so the two agree
closely, not bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import onnx
import torch

from ...motionlib.library import MotionLibrary, solid_boxes
from ...motionlib.robot import RobotConfig, build_mj_model, build_mj_spec, load_robot_config
from ...motionlib.robot.collision import place_boxes
from ...motionlib.trajectory import FRAME_FIELDS
from ..env.observations import ObsInputs, term_functions
from ..env.rewards import TrackingState
from ..env.sampling import keypoint_error
from ..physics.model import add_box_pool, box_geoms, unprune_world
from .report import SUCCESS_HEIGHT, ClipResult


@dataclass(frozen=True)
class PolicyMetadata:
    """What a deployment stack reads from an exported policy (arrays in its joint order)."""

    joint_names: list[str]
    stiffness: np.ndarray  # (J,) N m/rad
    damping: np.ndarray  # (J,) N m s/rad
    default_joint_pos: np.ndarray  # (J,) rad
    action_scale: np.ndarray  # (J,) rad per unit action
    action_offset: str  # "default" or "reference" (what a zero action targets)
    policy_dt: float  # s
    observation_names: list[str]
    observation_dims: list[int]
    observation_layout: str
    body_names: list[str]
    anchor_body: str
    root_body: str
    terrain: str = "off"  # "off" or "library" (the clip's support boxes in the physics)
    terrain_box_margin: float = 0.0  # m the stored footprints are shrunk by

    @classmethod
    def from_onnx(cls, path: str | Path) -> PolicyMetadata:
        meta = {
            p.key: p.value for p in onnx.load(str(path), load_external_data=False).metadata_props
        }
        need = (
            "joint_names",
            "joint_stiffness",
            "joint_damping",
            "default_joint_pos",
            "action_scale",
            "policy_dt",
            "observation_names",
            "observation_dims",
            "body_names",
            "anchor_body_name",
            "root_body_name",
        )
        missing = [k for k in need if k not in meta]
        if missing:
            raise ValueError(
                f"{path}: ONNX metadata lacks {', '.join(missing)}; export the policy with "
                "`stubborn export` of this Stubborn"
            )
        floats = lambda key: np.array([float(v) for v in meta[key].split(",")])  # noqa: E731
        return cls(
            joint_names=meta["joint_names"].split(","),
            stiffness=floats("joint_stiffness"),
            damping=floats("joint_damping"),
            default_joint_pos=floats("default_joint_pos"),
            action_scale=floats("action_scale"),
            # files exported before the setting existed are default-pose policies
            action_offset=meta.get("action_offset", "default"),
            policy_dt=float(meta["policy_dt"]),
            observation_names=meta["observation_names"].split(","),
            observation_dims=[int(v) for v in meta["observation_dims"].split(",")],
            observation_layout=meta.get("observation_layout", "unknown"),
            body_names=meta["body_names"].split(","),
            anchor_body=meta["anchor_body_name"],
            root_body=meta["root_body_name"],
            # files exported before terrain existed were trained on a flat floor
            terrain=meta.get("terrain", "off"),
            terrain_box_margin=float(meta.get("terrain_box_margin", 0.0)),
        )


class Sim2Sim:
    """One MuJoCo simulation of the G1 driven by an ONNX policy (module docstring).

    Args:
        policy: path of the exported .onnx file.
        robot: the robot whose model is built (default the bundled G1); its gains, default pose
            and rates are not used: those come from the policy's metadata.
    """

    def __init__(self, policy: str | Path, robot: RobotConfig | None = None):
        import onnxruntime as ort

        self.path = Path(policy)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such ONNX policy")
        self.meta = meta = PolicyMetadata.from_onnx(self.path)
        self.session = ort.InferenceSession(str(self.path), providers=["CPUExecutionProvider"])
        self.robot = robot or load_robot_config()
        self._build(0)
        m = self.model

        functions = term_functions()
        unknown = [n for n in meta.observation_names if n not in functions or n == "contacts"]
        if unknown:
            raise ValueError(
                f"{self.path}: the policy reads observation terms {unknown} that sim2sim "
                "cannot compute"
            )
        self.terms = [functions[n] for n in meta.observation_names]
        J = len(meta.joint_names)
        try:
            joints = [m.joint(n) for n in meta.joint_names]
            self.bodies = [m.body(n).id for n in meta.body_names]
        except KeyError as exc:
            raise ValueError(
                f"{self.path}: names a joint or body the robot model lacks ({exc})"
            ) from None
        self.qpos_adr = np.array([j.qposadr[0] for j in joints])
        self.dof_adr = np.array([j.dofadr[0] for j in joints])
        by_joint = {int(m.actuator_trnid[i, 0]): i for i in range(m.nu)}
        self.actuators = np.array([by_joint[j.id] for j in joints])
        self._set_gains()
        self.decimation = round(meta.policy_dt / m.opt.timestep)
        if self.decimation < 1 or abs(self.decimation * m.opt.timestep - meta.policy_dt) > 1e-9:
            raise ValueError(
                f"{self.path}: policy_dt {meta.policy_dt} s is no multiple of the model's "
                f"timestep {m.opt.timestep} s"
            )
        self.anchor = meta.body_names.index(meta.anchor_body)
        self.root = meta.body_names.index(meta.root_body)
        self.obs_dim = sum(meta.observation_dims)
        self.num_joints = J

    def _build(self, num_boxes: int) -> None:
        """The robot model (:func:`build_mj_model`'s), with a pool of ``num_boxes`` parked terrain
        boxes (:mod:`stubborn.trainer.physics.model`) when a clip has support boxes."""
        if num_boxes == 0:
            self.model = build_mj_model(self.robot)
        else:
            spec = build_mj_spec(self.robot)
            add_box_pool(spec, num_boxes)
            self.model = spec.compile()
            unprune_world(self.model)
        self.data = mujoco.MjData(self.model)

    def _set_gains(self) -> None:
        # Position actuators: force = kp (target - q) - kd qdot.
        m, meta = self.model, self.meta
        m.actuator_gainprm[self.actuators, 0] = meta.stiffness
        m.actuator_biasprm[self.actuators, 1] = -meta.stiffness
        m.actuator_biasprm[self.actuators, 2] = -meta.damping

    def _place_terrain(self, boxes: list[dict]) -> None:
        """The clip's support boxes in the model (terrain "library"), the pool grown as needed."""
        if self.meta.terrain == "off":
            return
        pool = box_geoms(self.model)
        if len(boxes) > len(pool):
            self._build(len(boxes))
            self._set_gains()
            pool = box_geoms(self.model)
        lo, hi = solid_boxes(boxes, self.meta.terrain_box_margin)
        place_boxes(self.model, pool, lo, hi)

    # -------------------------------------------------------------------------------- state
    def _robot_state(self) -> tuple[TrackingState, np.ndarray, np.ndarray]:
        m, d = self.model, self.data
        vel = np.zeros((len(self.bodies), 6))
        for k, b in enumerate(self.bodies):
            mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, b, vel[k], 0)
        t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)[None]  # noqa: E731
        q, v = d.qpos.copy(), d.qvel.copy()
        state = TrackingState.from_world(
            t(q[:3]),
            t(q[3:7]),
            t(d.xpos[self.bodies]),
            t(d.xquat[self.bodies]),
            t(vel[:, 3:]),
            t(vel[:, :3]),
            t(q[self.qpos_adr]),
            t(v[self.dof_adr]),
        )
        return state, q, v

    def _observation(
        self,
        robot: TrackingState,
        q: np.ndarray,
        v: np.ndarray,
        ref: dict,
        ref_state: TrackingState,
        last_action: np.ndarray,
    ) -> np.ndarray:
        t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
        s = ObsInputs(
            robot=robot,
            ref=ref_state,
            root_pos_w=t(q[:3])[None],
            root_quat_w=t(q[3:7])[None],
            root_lin_vel_w=t(v[:3])[None],
            root_ang_vel_b=t(v[3:6])[None],
            ref_root_pos_w=ref["root_pos"],
            default_joint_pos=t(self.meta.default_joint_pos),
            last_action=t(last_action)[None],
            contact_forces=torch.zeros(1, 0, 3),
            contact_threshold=0.0,
            anchor=self.anchor,
        )
        parts = [f(s) for f in self.terms]
        dims = [p.shape[1] for p in parts]
        if dims != self.meta.observation_dims:
            raise ValueError(
                f"{self.path}: observation terms have sizes {dims} here, the metadata says "
                f"{self.meta.observation_dims}"
            )
        return torch.cat(parts, dim=1).numpy()

    # ---------------------------------------------------------------------------------- run
    def run_clip(
        self,
        lib: MotionLibrary,
        name: str,
        success_height: float = SUCCESS_HEIGHT,
        record: bool = False,
    ) -> tuple[ClipResult, tuple[np.ndarray, np.ndarray] | None]:
        """Play clip ``name`` of ``lib`` (opened by :meth:`open_library`); returns its metrics
        and, with ``record``, (robot qpos, reference qpos) (T, nq), world frame."""
        meta = self.meta
        clip = lib.clip(name)
        ref_all = lib.clip_fields(name)
        order = [lib.joint_names.index(n) for n in meta.joint_names]
        T = clip.length
        ref_of = lambda k: {key: val[k : k + 1] for key, val in ref_all.items()}  # noqa: E731

        def ref_state(r):
            return TrackingState.from_world(
                r["root_pos"],
                r["root_quat"],
                r["body_pos_w"],
                r["body_quat_w"],
                r["body_lin_vel_w"],
                r["body_ang_vel_w"],
                r["joint_pos"][:, order],
                r["joint_vel"][:, order],
            )

        self._place_terrain(clip.support)
        m, d = self.model, self.data
        r0 = ref_of(0)
        mujoco.mj_resetData(m, d)
        d.qpos[:3], d.qpos[3:7] = r0["root_pos"][0].numpy(), r0["root_quat"][0].numpy()
        d.qpos[self.qpos_adr] = r0["joint_pos"][0, order].numpy()
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, d.qpos[3:7])
        d.qvel[:3] = r0["body_lin_vel_w"][0, self.root].numpy()
        d.qvel[3:6] = (
            R.reshape(3, 3).T @ r0["body_ang_vel_w"][0, self.root].numpy()
        )  # free joint: body frame
        d.qvel[self.dof_adr] = r0["joint_vel"][0, order].numpy()
        mujoco.mj_forward(m, d)

        action = np.zeros(self.num_joints)
        robot, q, v = self._robot_state()
        ref_t = ref_state(r0)
        obs = self._observation(robot, q, v, r0, ref_t, action)
        sums, scored, max_dz, diverged = np.zeros(4), 0, 0.0, False
        prev_v, prev_v_ref = robot.joint_vel, ref_t.joint_vel
        frames = [(q.copy(), self._ref_qpos(r0, order))] if record else []
        for k in range(1, T):
            action = self.session.run(None, {"obs": obs.astype(np.float32)})[0][0].astype(
                np.float64
            )
            base = (
                ref_all["joint_pos"][k, order].double().numpy()
                if meta.action_offset == "reference"
                else meta.default_joint_pos
            )
            d.ctrl[self.actuators] = base + meta.action_scale * action
            for _ in range(self.decimation):
                mujoco.mj_step(m, d)
            if not np.isfinite(d.qvel).all() or np.abs(d.qvel).max() > 1000.0:
                diverged = True
                break
            rk = ref_of(k)
            robot, q, v = self._robot_state()
            ref_t = ref_state(rk)
            e_pos = float(keypoint_error(robot.body_pos, ref_t.body_pos)[0])
            jv, jv_ref = robot.joint_vel, ref_t.joint_vel
            sums += [
                e_pos,
                float((robot.joint_pos - ref_t.joint_pos).abs().mean()),
                float((jv - jv_ref).abs().mean()),
                float(((jv - prev_v) - (jv_ref - prev_v_ref)).abs().mean()) / meta.policy_dt,
            ]
            scored += 1
            max_dz = max(max_dz, abs(float(rk["root_pos"][0, 2]) - float(q[2])))
            prev_v, prev_v_ref = jv, jv_ref
            if record:
                frames.append((q.copy(), self._ref_qpos(rk, order)))
            obs = self._observation(robot, q, v, rk, ref_t, action)
        result = ClipResult.from_sums(name, 0, T, scored, sums, max_dz, diverged, success_height)
        recording = None
        if record:
            robot_q, ref_q = (np.stack(x) for x in zip(*frames))
            recording = (robot_q, ref_q)
        return result, recording

    def _ref_qpos(self, r: dict, order: list[int]) -> np.ndarray:
        q = np.zeros(self.model.nq)
        q[:3], q[3:7] = r["root_pos"][0].numpy(), r["root_quat"][0].numpy()
        q[self.qpos_adr] = r["joint_pos"][0, order].numpy()
        return q

    def open_library(self, path: str | Path) -> MotionLibrary:
        """The library with the policy's tracked bodies, checked to run at the policy rate."""
        lib = MotionLibrary.open(
            path,
            fields=FRAME_FIELDS,
            bodies=self.meta.body_names,
            device="cpu",
            expected_fingerprint=self.robot.fingerprint,
        )
        if abs(lib.fps * self.meta.policy_dt - 1.0) > 1e-6:
            raise ValueError(
                f"{path}: the library is at {lib.fps:g} Hz, the policy runs at "
                f"{1 / self.meta.policy_dt:g} Hz: rebuild the library at that rate"
            )
        missing = [n for n in self.meta.joint_names if n not in lib.joint_names]
        if missing:
            raise ValueError(f"{path}: the library lacks the policy's joints {missing}")
        return lib
