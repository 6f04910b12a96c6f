"""Batched motion-tracking env for the G1 (rsl-rl ``VecEnv``), the Stubborn method.

Each env holds a global frame index into the motion library (all clips concatenated) that
advances by one frame per policy step (library rate = policy rate = 50 Hz). An episode starts at a
frame drawn by adaptive sampling (paper Eqs. (4)-(6)), from the reference state there plus small
noise, and ends by

- a probabilistic termination (paper Eqs. (1)-(2), ``dones`` that PPO does not bootstrap through),
- a time-out (``extras["time_outs"]``): T_max = 1000 steps, or the reference reaching the last
  frame of its clip (episodes never run past their clip), or diverged physics (reset and counted).

Tracking representation (paper Appendix): robot and reference bodies are compared in their own
yaw-aligned root frames Psi (``p~``, ``R~``; root = pelvis); only the root's height and
gravity-relative orientation stay in the world frame. Every observation and reward below is
therefore unchanged when the whole world (robot and reference) is rotated about z or shifted.

Observations (rsl-rl groups "actor" and "critic"): the terms of
:class:`~stubborn.trainer.env.observations.ObservationsCfg`, each defined once there (function, size,
noise, groups); by default the actor reads proprioception and the reference only (157 columns),
the critic everything (319).

Actions: joint position targets = default pose + action_scale * action (BeyondMimic's action
model, docs/REFERENCES.md), or with ``EnvCfg.action_offset = "reference"`` the reference's joint
positions at the frame the step moves to + action_scale * action (a residual),
held for the 4 substeps of a policy step after the randomized action delay.

Reset noise, domain randomization and pushes: :mod:`.randomization`; the precomputed reference:
:mod:`.reference`; the boxes a clip's actor stood on, placed in its envs' physics: :mod:`.terrain`.

Interface (rsl-rl ``VecEnv``; N = num_envs, J = 29 joints, D_a / D_c = actor / critic columns):
    get_observations() -> TensorDict {"actor": (N, D_a), "critic": (N, D_c)} float32
    step(actions (N, J)) -> (observations as above, rewards (N,) float32, dones (N,) bool,
                             extras {"time_outs": (N,) bool, "log": {name: scalar tensor}})
    num_envs, num_actions (J), max_episode_length, episode_length_buf (N,) long, device
"""

from __future__ import annotations

import dataclasses
import hashlib
import time

import torch
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from ...motionlib.library import MotionLibrary
from ...motionlib.robot import RobotConfig, load_robot_config
from ...motionlib.trajectory import FRAME_FIELDS
from ..physics import PhysicsBackend, PhysicsParams, make_backend
from ..physics.model import build_training_spec
from . import randomization as rnd
from .config import EnvCfg, ResetCfg
from .ground_contact import reference_on_ground
from .observations import (
    Dims,
    ObsInputs,
    compute_groups,
    noise_scale,
    obs_layout,
    observation_terms,
)
from .reference import Reference, ReferenceTable
from .rewards import RewardInputs, TrackingState, compute_rewards
from .sampling import AdaptiveSampler, EpisodeErrorTracker, keypoint_error, valid_starts
from .termination import TerminationOut, probabilistic_termination
from .terrain import ClipTerrain

NO_RESET_NOISE = ResetCfg(**{f.name: 0.0 for f in dataclasses.fields(ResetCfg)})
"""Episodes start exactly at the reference state (the perturbation warm-up)."""


class TrackingEnv(VecEnv):
    """N envs tracking a motion library; see the module docstring for the MDP.

    Args:
        cfg: env configuration.
        motions: path of a motion library, or an opened :class:`MotionLibrary` (all fields,
            at least the tracked bodies).
        device: torch device of every tensor the env returns.
        seed: seeds the env's random streams (resets, noise, PT, DR, pushes).
        robot: robot configuration (default the bundled G1).
        backend: physics; default ``cfg.backend`` (:func:`~stubborn.trainer.physics.make_backend`)
            for ``cfg.num_envs`` envs.
    """

    def __init__(
        self,
        cfg: EnvCfg,
        motions: str | MotionLibrary,
        device: torch.device | str = "cpu",
        seed: int = 0,
        robot: RobotConfig | None = None,
        backend: PhysicsBackend | None = None,
    ):
        self.cfg = cfg
        self.robot = robot = robot or load_robot_config()
        self.device = torch.device(device)
        self.num_envs = N = cfg.num_envs
        self.num_actions = J = robot.num_joints
        self.max_episode_length = cfg.episode_length
        self.termination = cfg.termination
        """The termination rule applied; the runner switches it during a hard-termination warm-up."""
        self.perturbed = True
        """Whether pushes, reset noise and domain randomization apply (as configured); the runner
        turns them off during ``cfg.perturbation_warmup_iterations``."""
        self.decimation = robot.decimation
        self.step_dt = robot.policy_dt
        self.gen = torch.Generator(device=self.device).manual_seed(seed)

        lib = (
            motions
            if isinstance(motions, MotionLibrary)
            else MotionLibrary.open(
                motions,
                fields=FRAME_FIELDS,
                bodies=list(robot.tracked_bodies),
                device=str(self.device),
                expected_fingerprint=robot.fingerprint,
                verify=cfg.verify_library,
            )
        )
        if abs(lib.fps * self.step_dt - 1.0) > 1e-6:
            raise ValueError(
                f"{lib.path}: the library is at {lib.fps} Hz; the trainer needs one frame per "
                f"policy step ({1 / self.step_dt:g} Hz): rebuild it at that rate"
            )
        if lib.joint_names != list(robot.joint_names):
            raise ValueError(f"{lib.path}: joint names differ from the robot configuration")
        if lib.body_names != list(robot.tracked_bodies):
            raise ValueError(
                f"{lib.path}: open the library with bodies={list(robot.tracked_bodies)}"
            )
        self.library_path = str(lib.path)
        self.library_fingerprint = lib.fingerprint  # the robot the library was made for
        self.library_id = library_id(lib)
        self.clips = lib.clips
        self.num_frames = lib.num_frames
        self.clip_index = lib.clip_index.to(self.device)
        self.frames_left = lib.frames_left.to(self.device)
        self._reference = ReferenceTable(lib, robot.root_body, self.device)
        self.terrain = ClipTerrain(lib.clips, cfg.terrain, self.device, self.library_path)

        self.backend = backend or make_backend(
            cfg.backend,
            robot,
            N,
            robot.tracked_bodies,
            self.device,
            base_body=cfg.domain_rand.base_body,
            max_qvel=cfg.max_qvel,
            nthread=cfg.nthread,
            nconmax=cfg.nconmax,
            njmax=cfg.njmax,
            num_boxes=self.terrain.pool_size,
        )
        if self.backend.num_boxes != self.terrain.pool_size:
            raise ValueError(
                f"the physics backend holds {self.backend.num_boxes} terrain boxes per env, the "
                f"library's terrain needs {self.terrain.pool_size}"
            )
        self.body_names = self.backend.body_names
        self.anchor = self.body_names.index(robot.anchor_body)
        undesired = [
            i
            for i, b in enumerate(self.backend.contact_body_names)
            if b not in robot.allowed_contacts
        ]
        self.undesired_contacts = torch.tensor(undesired, device=self.device)
        # (F, C_u) bool: frames where the reference rests that body on the floor itself
        self.reference_contacts = self._reference_contacts(
            [self.backend.contact_body_names[i] for i in undesired]
        )
        dims = Dims(J, len(self.body_names), len(self.backend.contact_body_names))
        self.obs_terms = observation_terms(cfg.observations, dims)
        self.obs_layout = obs_layout(cfg.observations, dims)
        """Group -> [(term, columns)] in concatenation order (what checkpoints and ONNX record)."""
        self._noise_scale = noise_scale(cfg.observations, dims, self.device)

        f32 = {"dtype": torch.float32, "device": self.device}
        self.default_joint_pos = torch.as_tensor(robot.default_joint_pos, **f32)
        self.action_scale = torch.as_tensor(robot.action_scale, **f32)
        self.joint_limits = self.backend.joint_limits.to(self.device)

        # paper Algorithm 1: AdpS over all reference frames; a clip's last frame cannot start one,
        # nor, on a flat floor (by default), a frame whose source stands above it (flat_ground).
        starts = valid_starts(self.frames_left, lib.flat_ground, cfg.sampling, self.terrain.enabled)
        self.sampler = AdaptiveSampler(
            self.num_frames, cfg.sampling, self.device, valid_start_mask=starts
        )
        self.tracker = EpisodeErrorTracker(N, self.device)

        long = {"dtype": torch.long, "device": self.device}
        self.frame = torch.zeros(N, **long)
        self.start_frame = torch.zeros(N, **long)
        self.episode_length_buf = torch.zeros(N, **long)
        self.actions = torch.zeros(N, J, **f32)
        self.prev_actions = torch.zeros(N, J, **f32)
        self.prev_target = self.default_joint_pos.repeat(N, 1)
        self.delay = torch.zeros(N, **long)
        self.push_timer = torch.zeros(N, **long)
        self.e_kp = torch.zeros(N, **f32)
        self.num_diverged = 0
        self.step_time_s = 0.0
        """Wall time spent in :meth:`step` so far (the runner reads and resets it per iteration)."""
        self._substep = torch.arange(self.decimation, device=self.device)

        self.reset(torch.arange(N, device=self.device))

    # ---------------------------------------------------------------------------------- reference
    def reference(self, frames: torch.Tensor) -> Reference:
        """The reference at global frames (E,) long."""
        return self._reference(frames)

    def action_base(self, frames: torch.Tensor) -> torch.Tensor:
        """What a zero action targets when the reference is at ``frames`` (E,) long: (E, J) rad,
        or the default pose (J,) (see ``EnvCfg.action_offset``)."""
        if self.cfg.action_offset == "reference":
            # clamped: a clip's last frame is never stepped from, but the library's last row ends all
            return self._reference.joint_pos(frames.clamp_max(self.num_frames - 1))
        return self.default_joint_pos

    # -------------------------------------------------------------------------------- evaluation
    def robot_tracking_state(self) -> TrackingState:
        """The robot's :class:`TrackingState` at the backend's current state (paper Appendix)."""
        be = self.backend
        q, v = be.qpos, be.qvel
        return TrackingState.from_world(
            q[:, :3],
            q[:, 3:7],
            be.body_pos_w,
            be.body_quat_w,
            be.body_lin_vel_w,
            be.body_ang_vel_w,
            q[:, 7:],
            v[:, 6:],
        )

    def _reference_contacts(self, bodies: list[str]) -> torch.Tensor:
        """(F, C_u) bool on the device, :func:`~.ground_contact.reference_on_ground` of every
        library frame for the undesired-contact bodies."""
        ref = self._reference(torch.arange(self.num_frames, device=self.device))
        qpos = torch.cat([ref.root_pos, ref.root_quat, ref.tracking.joint_pos], dim=1)
        model = build_training_spec(self.robot).compile()
        on = reference_on_ground(
            model, qpos.double().cpu().numpy(), bodies, self.cfg.reference_contact_height
        )
        return torch.as_tensor(on, device=self.device)

    def evaluate(self) -> tuple[TrackingState, Reference, dict[str, torch.Tensor], TerminationOut]:
        """Robot state, reference, weighted reward terms and PT outcome at the current state/frames."""
        robot = self.robot_tracking_state()
        ref = self.reference(self.frame)
        q = self.backend.qpos
        contacts = self.backend.contact_forces.index_select(1, self.undesired_contacts)
        # a body the reference itself puts on the floor may touch it (ground_contact.py)
        contacts = contacts * ~self.reference_contacts[self.frame].unsqueeze(-1)
        # paper Table: reward terms.
        rewards = compute_rewards(
            self.cfg.rewards,
            RewardInputs(robot, ref.tracking, self.actions, self.prev_actions, contacts),
        )
        # paper Eqs. (1)-(2): PT on the root height (world) and orientation errors.
        term = probabilistic_termination(
            self.termination,
            ref.root_pos[:, 2],
            q[:, 2],
            ref.root_quat,
            q[:, 3:7],
            generator=self.gen,
        )
        return robot, ref, rewards, term

    def obs_inputs(self, robot: TrackingState, ref: Reference) -> ObsInputs:
        """What the observation terms read at the current state."""
        q, v = self.backend.qpos, self.backend.qvel
        return ObsInputs(
            robot=robot,
            ref=ref.tracking,
            root_pos_w=q[:, :3],
            root_quat_w=q[:, 3:7],
            root_lin_vel_w=v[:, :3],
            root_ang_vel_b=v[:, 3:6],
            ref_root_pos_w=ref.root_pos,
            default_joint_pos=self.default_joint_pos,
            last_action=self.actions,
            contact_forces=self.backend.contact_forces,
            contact_threshold=self.cfg.rewards.contact_force_threshold,
            anchor=self.anchor,
        )

    def compute_observations(self, robot: TrackingState, ref: Reference) -> TensorDict:
        """The observation groups (:mod:`~stubborn.trainer.env.observations`) at the current state;
        the actor's copy gets its terms' noise."""
        groups = compute_groups(self.obs_terms, self.obs_inputs(robot, ref))
        if self.cfg.observations.noise_enabled:
            actor = groups["actor"]
            noise = torch.rand(actor.shape, generator=self.gen, device=self.device) * 2.0 - 1.0
            groups["actor"] = actor + noise * self._noise_scale
        return TensorDict(groups, batch_size=[self.num_envs], device=self.device)

    def get_observations(self) -> TensorDict:
        return self._obs

    # -------------------------------------------------------------------------------------- step
    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        t_start = time.perf_counter()
        N = self.num_envs
        self.prev_actions = self.actions
        # A copy: resets zero rows of the env's action buffers in place, and the caller (rsl-rl's
        # rollout storage) still holds the tensor it passed.
        self.actions = actions.to(self.device, torch.float32, copy=True)
        target = self.action_base(self.frame + 1) + self.action_scale * self.actions
        # Action delay (paper Table: DR): the previous target holds for the first `delay` substeps.
        held = (self._substep < self.delay.unsqueeze(1)).unsqueeze(-1)
        targets = torch.where(held, self.prev_target.unsqueeze(1), target.unsqueeze(1))
        self.prev_target = target

        # e_kp of the state the step starts from: frames t0 .. t0 + T - 1 of paper Eq. (4).
        self.tracker.add(self.e_kp)
        if self.cfg.push.enabled and self.perturbed:
            rnd.push(
                self.cfg.push, self.backend, self.push_timer, self.step_dt, self.gen, self.device
            )
        self.backend.step(targets)
        self.frame += 1
        self.episode_length_buf += 1

        robot, ref, rewards, term = self.evaluate()
        diverged = self.backend.diverged
        clip_end = self.frames_left[self.frame] == 0
        t_max = self.episode_length_buf >= self.max_episode_length
        terminated = term.terminated & ~diverged
        time_outs = (clip_end | t_max | diverged) & ~terminated
        dones = terminated | time_outs
        reward = torch.where(diverged, 0.0, rewards["total"])
        self.e_kp = keypoint_error(robot.body_pos, ref.tracking.body_pos)

        log = {f"/reward/{k}": v.mean() for k, v in rewards.items()}
        log.update(
            {
                "/tracking/keypoint_error": self.e_kp.mean(),
                "/tracking/joint_pos_error": (robot.joint_pos - ref.tracking.joint_pos)
                .abs()
                .mean(),
                "/tracking/root_height_error": term.err_z.abs().mean(),
                "/tracking/root_ori_error": term.err_quat.mean(),
                "/tracking/unstable_fraction": term.unstable.float().mean(),
                "/termination/pt_per_1000_steps": terminated.float().sum() * (1000.0 / N),
            }
        )
        env_ids = dones.nonzero().squeeze(-1)
        if len(env_ids) > 0:
            log["/episode/length"] = self.episode_length_buf[env_ids].float().mean()
            n_div = int(diverged.sum())
            self.num_diverged += n_div
            log.update(
                self.reset(
                    env_ids,
                    finished=True,
                    reached_tmax=(t_max | clip_end)[env_ids],
                    diverged=diverged[env_ids],
                )
            )
            robot, ref = self.robot_tracking_state(), self.reference(self.frame)
            self.e_kp = keypoint_error(robot.body_pos, ref.tracking.body_pos)
        log["/physics/diverged_resets_total"] = float(self.num_diverged)
        self.sampler.synchronize()  # multi-process runs: all ranks' AdpS increments (else no-op)
        self._obs = self.compute_observations(robot, ref)
        self.step_time_s += time.perf_counter() - t_start
        return self._obs, reward, dones, {"time_outs": time_outs, "log": log}

    # ------------------------------------------------------------------------------------- reset
    def reset(
        self,
        env_ids: torch.Tensor,
        finished: bool = False,
        reached_tmax: torch.Tensor | None = None,
        diverged: torch.Tensor | None = None,
        start_frames: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Start new episodes in envs ``env_ids`` (E,) long; returns log entries.

        With ``finished``, the ending episodes first update the sampler (paper Eqs. (4)-(6), one
        vectorised update for all of them): ``reached_tmax`` (E,) is ``(T == T_max) | clip_end``
        (see sampling.py) and ``diverged`` (E,) episodes are left out (their error says nothing
        about the motion). ``start_frames`` (E,) overrides the sampled start frames.
        """
        log = {}
        e_bar = self.tracker.finish(env_ids)
        if finished:
            ok = ~diverged
            self.sampler.update(
                self.start_frame[env_ids][ok],
                self.episode_length_buf[env_ids][ok],
                e_bar[ok],
                reached_tmax[ok],
            )
            log["/episode/mean_keypoint_error"] = (
                e_bar[ok].mean() if bool(ok.any()) else torch.tensor(0.0)
            )
        E = len(env_ids)
        t0 = (
            self.sampler.sample(E, generator=self.gen)
            if start_frames is None
            else start_frames.to(self.device)
        )
        self.frame[env_ids] = t0
        self.start_frame[env_ids] = t0
        self.episode_length_buf[env_ids] = 0
        self.actions[env_ids] = 0.0
        self.prev_actions[env_ids] = 0.0
        self.prev_target[env_ids] = self.action_base(t0)
        gen, dev = self.gen, self.device
        self.push_timer[env_ids] = rnd.push_interval(self.cfg.push, E, self.step_dt, gen, dev)

        noise = self.cfg.reset if self.perturbed else NO_RESET_NOISE
        qpos, qvel = rnd.reset_state(noise, self.reference(t0), self.joint_limits, gen, dev)
        self.backend.set_state(env_ids, qpos, qvel)
        dr = self.cfg.domain_rand
        if dr.enabled:
            J, L = self.num_actions, len(self.backend.link_names)
            if self.perturbed:
                params = rnd.physics_params(dr, E, J, L, gen, dev)
                delay = rnd.action_delay(dr, E, self.backend.sim_dt, gen, dev)
            else:  # the model's own values (its floor friction is MuJoCo's default, 1)
                params = PhysicsParams.nominal(E, J, L, device=dev)
                delay = torch.zeros(E, dtype=torch.long, device=dev)
            self.backend.set_params(env_ids, params)
            self.delay[env_ids] = delay
        if self.terrain.enabled:  # after set_params: the boxes take the floor's friction by default
            lo, hi, friction = self.terrain.draw(self.clip_index[t0], gen)
            self.backend.set_boxes(env_ids, lo, hi, friction)
        if not finished:
            robot = self.robot_tracking_state()
            ref = self.reference(self.frame)
            self.e_kp = keypoint_error(robot.body_pos, ref.tracking.body_pos)
            self._obs = self.compute_observations(robot, ref)
        return log

    # --------------------------------------------------------------------------------- sampler
    def hardest_segments(self, k: int = 10, seg_len: int = 50) -> list[tuple[str, int, float]]:
        """The k library windows of ``seg_len`` frames with the highest mean AdpS weight, as
        (clip name, first frame within the clip, mean weight)."""
        starts, weights = self.sampler.hardest_segments(k, seg_len)
        out = []
        for s, w in zip(starts.tolist(), weights.tolist()):
            clip = self.clips[int(self.clip_index[s])]
            out.append((clip.name, s - clip.start, w))
        return out


def library_id(lib: MotionLibrary) -> str:
    """Identity of a library's frame index (clip names and lengths): AdpS weights are per frame."""
    h = hashlib.sha256()
    for clip in lib.clips:
        h.update(f"{clip.name}\0{clip.length}\n".encode())
    return h.hexdigest()[:16]
