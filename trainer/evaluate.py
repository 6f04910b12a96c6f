"""Closed-loop evaluation of a tracking policy: per-clip tracking metrics and the push-recovery test.

Setting. Every clip is played once from its first frame to its last, one env per clip, many clips in
parallel, with nominal physics (MuJoCo on the CPU, or MuJoCo Warp on a CUDA device: the eval's
``--backend``, not the training run's): no domain randomization, no action delay, no observation
noise, no random pushes and no termination (neither PT nor hard: a fall stays in the averages). The
robot starts exactly in the reference state of the clip's first frame (root pose and velocity, joint
positions and velocities; no reset noise) and is driven by the deterministic policy (the mean of
rsl-rl's Gaussian, the runner's inference policy). After policy step k = 1 .. T-1 (20 ms each; the
library runs at the policy rate, one frame per step) the robot is compared with reference frame k of
the clip (T frames).

Per-step errors (B = the 14 tracked bodies of ``data/g1.toml``, pelvis included; J = 29 joints):

- body position error  e_pos(k) = 1/B sum_b || p~_b(k) - p~_b^ref(k) ||_2, metres, where
  p~_b = Rz(psi)^T (p_b^W - p_pelvis^W) is body b's position in the yaw-aligned root frame of its
  own pelvis (psi = Z-Y-X yaw of the pelvis; the robot's for the robot, the reference's for the
  reference; paper Appendix). Global drift and heading do not count; the pelvis' tilt does. It is
  the trainer's keypoint error e_kp (the pelvis term is 0 by construction and still counts in 1/B).
- joint position error e_q(k)   = 1/J sum_j |q_j(k) - q_j^ref(k)|, rad.
- joint velocity error e_qd(k)  = 1/J sum_j |qd_j(k) - qd_j^ref(k)|, rad/s; the robot's from the
  simulator state, the reference's from the library (central differences of its joint positions).
- acceleration error   e_acc(k) = 1/J sum_j |a_j(k) - a_j^ref(k)|, rad/s^2, with the backward
  differences a(k) = (qd(k) - qd(k-1)) / 0.02 s of those velocities (k = 1 uses the start state).

Per clip, means over k = 1 .. T-1:

- MPBPE (mm) = 1000 mean e_pos; MPJPE (1e-3 rad) = 1000 mean e_q; MPJVE (1e-3 rad/s) =
  1000 mean e_qd; Delta-acc (rad/s^2) = mean e_acc.
- success: the pelvis height error |z^ref(k) - z(k)| stays below 0.25 m (PT's theta_pos) at every
  step. A diverged simulation (the backend rolls back non-finite or exploded states) ends a clip's
  scoring at that step and counts as a failure.

Overall: mean and (population) standard deviation over clips, every clip weighted equally, and the
success rate = the fraction of successful clips.

Recovery tests (paper Q2; protocols and statistics in :mod:`stubborn.trainer.recovery`): pushed
rollouts (``--push``) and fallen starts (``--fallen``) run as trials of their own, apart from the
nominal rollouts above, so the tracking table is never that of a pushed robot. Push directions and
fallen poses are drawn per trial, in clip order, from generators seeded with the test's seed, and
physics and policy are deterministic: the same seed gives the same result, whatever the batching.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import io
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict

from ..motionlib.library import LibraryError, MotionLibrary
from ..motionlib.robot import load_robot_config
from .backend import PhysicsBackend, drop_and_settle
from .checkpoint import check_compatible, inference_policy, read_checkpoint
from .config import EnvCfg, ResetCfg, TrainCfg, from_dict
from .env import TrackingEnv
from .recovery import (
    FallenTest,
    PushTest,
    RecoveryProbeCfg,
    RecoveryTracker,
    RecoveryTrial,
    fallen_drop_poses,
    fallen_summary,
    push_summary,
)
from .sampling import keypoint_error
from .torch_math import projected_gravity, quat_from_yaw, quat_mul, quat_rotate, yaw_from_quat

Policy = Callable[[TensorDict], torch.Tensor]
"""Observations (TensorDict with an "actor" group, (N, obs) each) -> actions (N, J)."""

SUCCESS_HEIGHT = 0.25
"""m: pelvis height error below which a clip counts as tracked (PT's theta_pos)."""
_NEVER = 1 << 40  # an episode cap no clip reaches


# ---------------------------------------------------------------------------------- settings
def eval_env_cfg(cfg: EnvCfg, num_envs: int, threads: int | None = None) -> EnvCfg:
    """The training env configuration with everything random or terminating switched off."""
    cfg = copy.deepcopy(cfg)
    cfg.num_envs = num_envs
    cfg.nthread = threads or cfg.nthread
    cfg.episode_length = cfg.sampling.t_max = _NEVER
    cfg.observations.noise_enabled = False
    cfg.domain_rand.enabled = False
    cfg.push.enabled = False
    cfg.termination.probabilistic = True
    cfg.termination.p_term = 0.0  # unstable states are still flagged, none ends an episode
    cfg.termination.hard_warmup_iterations = 0
    cfg.reset = ResetCfg(**{f.name: 0.0 for f in dataclasses.fields(ResetCfg)})
    return cfg


# ----------------------------------------------------------------------------------- results
@dataclass
class ClipResult:
    """One nominal rollout of a clip; units as in the column names."""

    clip: str
    trial: int
    frames: int
    """T, frames of the clip."""
    scored_frames: int
    """Steps scored: T - 1, fewer if the simulation diverged."""
    mpbpe_mm: float
    mpjpe_mrad: float
    mpjve_mrad_s: float
    delta_acc_rad_s2: float
    max_root_height_error_m: float
    success: bool
    diverged: bool

    @classmethod
    def from_sums(
        cls,
        clip: str,
        trial: int,
        frames: int,
        scored: int,
        sums,
        max_dz: float,
        diverged: bool,
        success_height: float,
    ) -> ClipResult:
        """From the per-step sums (4,) of body position error m, joint error rad, joint velocity
        error rad/s and acceleration difference rad/s^2 over `scored` steps: success while the
        root height error stayed below `success_height` m and the physics did not diverge."""
        mean = [float(x) / scored for x in sums] if scored else [float("nan")] * 4
        return cls(
            clip=clip,
            trial=trial,
            frames=frames,
            scored_frames=scored,
            mpbpe_mm=1000 * mean[0],
            mpjpe_mrad=1000 * mean[1],
            mpjve_mrad_s=1000 * mean[2],
            delta_acc_rad_s2=mean[3],
            max_root_height_error_m=max_dz,
            success=bool(max_dz < success_height and not diverged),
            diverged=diverged,
        )


@dataclass
class EvalReport:
    checkpoint: str
    library: str
    clips: list[ClipResult]
    """Nominal rollouts, one per clip: the tracking table."""
    push: PushTest | None
    success_height_m: float
    wall_s: float
    """Seconds of closed-loop simulation (env setup excluded), all tests together."""
    env_steps: int
    """Env steps simulated, padding and finished envs of a batch included."""
    push_trials: list[RecoveryTrial] = field(default_factory=list)
    fallen: FallenTest | None = None
    fallen_trials: list[RecoveryTrial] = field(default_factory=list)
    skipped: dict[str, list[str]] = field(default_factory=dict)
    """Test ("push", "fallen") -> clips too short to take part."""
    trajectories: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(
        default_factory=dict, repr=False
    )
    """With ``record``: clip name -> (robot qpos (T, 7 + J), reference qpos (T, 7 + J)), world
    frame; of the first push trial when there was a push, else of the nominal rollout."""

    METRICS = ("mpbpe_mm", "mpjpe_mrad", "mpjve_mrad_s", "delta_acc_rad_s2")

    def overall(self) -> dict:
        """Mean and std over clips of each nominal metric and the success rate."""
        return _overall(self.clips, self.METRICS)

    def push_summary(self) -> dict | None:
        if self.push is None:
            return None
        out = push_summary(self.push_trials, self.push.thresholds)
        out["tracking"] = _overall([t.tracking for t in self.push_trials], self.METRICS)
        return out

    def fallen_summary(self) -> dict | None:
        return (
            None
            if self.fallen is None
            else fallen_summary(self.fallen_trials, self.fallen.threshold)
        )

    def speed(self) -> dict:
        frames = sum(c.scored_frames for c in self.clips)
        return {
            "wall_s": self.wall_s,
            "env_steps": self.env_steps,
            "scored_frames": frames,
            "env_steps_per_s": self.env_steps / self.wall_s,
            "clips_per_s": len(self.clips) / self.wall_s,
        }

    def to_dict(self) -> dict:
        out = {
            "checkpoint": self.checkpoint,
            "library": self.library,
            "settings": {
                "success_height_m": self.success_height_m,
                "push": dataclasses.asdict(self.push) if self.push else None,
                "fallen": dataclasses.asdict(self.fallen) if self.fallen else None,
            },
            "overall": self.overall(),
            "clips": [dataclasses.asdict(c) for c in self.clips],
            "speed": self.speed(),
        }
        if self.push is not None:
            out["push"] = {
                "summary": self.push_summary(),
                "skipped_clips": self.skipped.get("push", []),
                "trials": [dataclasses.asdict(t) for t in self.push_trials],
            }
        if self.fallen is not None:
            out["fallen"] = {
                "summary": self.fallen_summary(),
                "skipped_clips": self.skipped.get("fallen", []),
                "trials": [dataclasses.asdict(t) for t in self.fallen_trials],
            }
        return out

    def to_json(self) -> str:
        # NaN (a clip with nothing scored) is written as null: strict JSON has no NaN.
        return json.dumps(_nan_to_none(self.to_dict()), indent=2)

    def to_csv(self) -> str:
        """One row per clip of the nominal rollouts (recovery trials: see the JSON report)."""
        fields = [f.name for f in dataclasses.fields(ClipResult)]
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(fields)
        for c in self.clips:
            writer.writerow(getattr(c, f) for f in fields)
        return buf.getvalue()


def _overall(rows: list, metrics: tuple[str, ...]) -> dict:
    """Mean and population std over rows (ClipResults or dicts) of each metric, and success rate."""
    get = (lambda r, k: r[k]) if rows and isinstance(rows[0], dict) else getattr
    out: dict = {"clips": len(rows)}
    for key in metrics:
        vals = torch.tensor(
            [get(r, key) for r in rows if get(r, "scored_frames") > 0], dtype=torch.float64
        )
        out[key] = float(vals.mean()) if len(vals) else float("nan")
        out[key + "_std"] = float(vals.std(unbiased=False)) if len(vals) else float("nan")
    out["success_rate"] = sum(bool(get(r, "success")) for r in rows) / max(len(rows), 1)
    return out


def _nan_to_none(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return x


# ---------------------------------------------------------------------------------- rollouts
@dataclass
class _Trials:
    """n rollouts to simulate, (n, ...) tensors (CPU); steps after the clip start."""

    start: torch.Tensor
    """(n,) long, global start frame (the clip's first)."""
    steps: torch.Tensor
    """(n,) long, steps scored: T - 1 for a whole clip."""
    event: torch.Tensor | None = None
    """(n,) long, the recovery event's step: a push acts from step event + 1; 0: fallen start."""
    window: torch.Tensor | None = None
    """(n,) long, W: recovery steps watched after the event."""
    push_vel: torch.Tensor | None = None
    """(n, 3) m/s, world frame, added to the root velocity after step ``event``."""
    drop_qpos: torch.Tensor | None = None
    """(n, 7 + J): start from this pose dropped and settled (:func:`drop_and_settle`)."""

    def __len__(self) -> int:
        return len(self.start)


class Evaluator:
    """Batched closed-loop rollouts of whole clips, one env per trial (module docstring).

    ``TrackingEnv.step`` times an episode out, and resets it, when its reference reaches the last
    frame of its clip, before the caller can read that state. The evaluator scores the last frame
    too, so it tells the env that no frame ends a clip (``env.frames_left``, read only for that
    time-out once the env is built) and restarts, itself, every env that sits on the last frame of
    its clip: every env's frame index stays inside its clip, and a finished clip's env idles,
    unscored, until the longest clip of its batch is done.

    Args:
        env_cfg: the training env configuration (made deterministic by :func:`eval_env_cfg`).
        motions: library path, or an opened :class:`MotionLibrary` (see :class:`TrackingEnv`).
        num_envs: parallel envs; trials run in batches of this size, sorted by length.
        threads: physics threads (default the configuration's).
        backend: physics for ``num_envs`` envs (default the one ``env_cfg.backend`` names).
        success_height: pelvis height error bound of a successful clip, m.
        device: torch device of the env's tensors (the policy must take observations there).
    """

    def __init__(
        self,
        env_cfg: EnvCfg,
        motions: str | MotionLibrary,
        num_envs: int,
        *,
        threads: int | None = None,
        backend: PhysicsBackend | None = None,
        success_height: float = SUCCESS_HEIGHT,
        device: str | torch.device = "cpu",
    ):
        self.env = env = TrackingEnv(
            eval_env_cfg(env_cfg, num_envs, threads), motions, device=device, backend=backend
        )
        self._last_frame = env.frames_left == 0
        env.frames_left = torch.ones_like(env.frames_left)
        self.success_height = success_height

    def _clip_ids(self, clip_ids: list[int] | None) -> list[int]:
        return list(range(len(self.env.clips))) if clip_ids is None else list(clip_ids)

    def run(
        self, policy: Policy, clip_ids: list[int] | None = None, record: bool = False
    ) -> tuple[list[ClipResult], dict, int, float]:
        """Nominal rollouts of clips ``clip_ids`` (indices into ``env.clips``, default all).

        Returns the per-clip results (in clip order), the recorded trajectories (``record``: clip
        name -> (robot qpos (T, nq), reference qpos (T, nq))), the env steps simulated and the wall
        time of the rollouts (s).
        """
        env = self.env
        clip_ids = self._clip_ids(clip_ids)
        clips = [env.clips[c] for c in clip_ids]
        trials = _Trials(
            torch.tensor([c.start for c in clips]), torch.tensor([c.length - 1 for c in clips])
        )
        out, recordings, env_steps, wall = self._batched(policy, trials, record)
        results = [self._clip_result(out, i, c.name, c.length, 0) for i, c in enumerate(clips)]
        trajectories = {c.name: recordings[i] for i, c in enumerate(clips)} if record else {}
        return results, trajectories, env_steps, wall

    def run_push(
        self,
        policy: Policy,
        push: PushTest,
        clip_ids: list[int] | None = None,
        record: bool = False,
    ) -> tuple[list[RecoveryTrial], list[str], dict, int, float]:
        """``push.trials`` pushed rollouts of each clip long enough for the test (whole clips).

        Returns the trials (clip order, then trial), the names of the clips too short to take part,
        recordings of each clip's first trial (``record``), env steps and wall time.
        """
        push.validate()
        env, dt = self.env, self.env.step_dt
        clips, skipped, sched = [], [], []
        for c in self._clip_ids(clip_ids):
            clip = env.clips[c]
            k, w = push.schedule(clip.length, dt)
            if w < 0:
                skipped.append(clip.name)
            else:
                clips.append(clip)
                sched.append((k, w))
        if not clips:
            return [], skipped, {}, 0, 0.0
        n, reps = len(clips) * push.trials, push.trials
        theta = (
            2
            * math.pi
            * torch.rand(n, generator=torch.Generator().manual_seed(push.seed), dtype=torch.float64)
        )
        theta = theta.float()
        sched_t = torch.tensor(sched).repeat_interleave(reps, dim=0)
        vel = torch.stack(
            [push.speed * torch.cos(theta), push.speed * torch.sin(theta), torch.zeros(n)], 1
        )
        trials = _Trials(
            torch.tensor([c.start for c in clips]).repeat_interleave(reps),
            torch.tensor([c.length - 1 for c in clips]).repeat_interleave(reps),
            event=sched_t[:, 0],
            window=sched_t[:, 1],
            push_vel=vel,
        )
        out, recordings, env_steps, wall = self._batched(policy, trials, record, push.thresholds)
        results = []
        for i in range(n):
            clip = clips[i // reps]
            r = self._recovery_trial(out, i, clip.name, i % reps, "push", push.thresholds)
            r.direction_deg = math.degrees(float(theta[i]))
            r.tracking = dataclasses.asdict(
                self._clip_result(out, i, clip.name, clip.length, i % reps)
            )
            results.append(r)
        traj = {c.name: recordings[i * reps] for i, c in enumerate(clips)} if record else {}
        return results, skipped, traj, env_steps, wall

    def run_fallen(
        self, policy: Policy, test: FallenTest, clip_ids: list[int] | None = None
    ) -> tuple[list[RecoveryTrial], list[str], int, float]:
        """``test.trials`` fallen starts per clip (recovery module docstring), the reference
        played from the clip's first frame for the window (shortened to the clip).

        Returns the trials (clip order, then trial), the clips too short to take part, env steps
        and wall time.
        """
        test.validate()
        env, dt = self.env, self.env.step_dt
        clips, skipped = [], []
        for c in self._clip_ids(clip_ids):
            clip = env.clips[c]
            (skipped if test.window(clip.length, dt) < 0 else clips).append(clip)
        skipped = [clip.name for clip in skipped]
        if not clips:
            return [], skipped, 0, 0.0
        reps, n = test.trials, len(clips) * test.trials
        start = torch.tensor([c.start for c in clips]).repeat_interleave(reps)
        window = torch.tensor([test.window(c.length, dt) for c in clips]).repeat_interleave(reps)
        root_xy = env.reference(start.to(env.device)).root_pos[:, :2].cpu()
        drop, poses = fallen_drop_poses(
            n,
            env.default_joint_pos.cpu(),
            env.joint_limits.cpu(),
            root_xy,
            torch.Generator().manual_seed(test.seed),
            test,
        )
        trials = _Trials(
            start, window, event=torch.zeros(n, dtype=torch.long), window=window, drop_qpos=drop
        )
        out, _, env_steps, wall = self._batched(policy, trials, False, (test.threshold,), test)
        results = []
        for i in range(n):
            r = self._recovery_trial(
                out, i, clips[i // reps].name, i % reps, out["pose"][i], (test.threshold,)
            )
            r.start_height_m = float(out["start_height"][i])
            r.drop_pose = poses[i]
            results.append(r)
        return results, skipped, env_steps, wall

    # -- batching ----------------------------------------------------------------------------
    def _batched(
        self,
        policy: Policy,
        trials: _Trials,
        record: bool,
        thresholds: tuple[float, ...] = (),
        fallen: FallenTest | None = None,
    ) -> tuple[dict, dict, int, float]:
        """Run ``trials`` in batches of ``num_envs``, longest first; per-trial outputs (n, ...)."""
        env = self.env
        order = torch.argsort(trials.steps, descending=True, stable=True)
        out: dict = {}
        recordings: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        env_steps, wall = 0, 0.0
        for lo in range(0, len(order), env.num_envs):
            idx = order[lo : lo + env.num_envs]
            part = _Trials(
                **{
                    f.name: None
                    if getattr(trials, f.name) is None
                    else getattr(trials, f.name)[idx]
                    for f in dataclasses.fields(_Trials)
                }
            )
            t0 = time.perf_counter()
            with _single_threaded_torch():
                chunk = self._run_batch(policy, part, record, thresholds, fallen)
            wall += time.perf_counter() - t0
            env_steps += env.num_envs * int(part.steps.max())
            for key, value in chunk.items():
                if key == "recordings":
                    recordings.update(zip(idx.tolist(), value))
                elif key == "pose":
                    out.setdefault(key, [None] * len(order))
                    for i, p in zip(idx.tolist(), value):
                        out[key][i] = p
                else:
                    if key not in out:
                        out[key] = torch.zeros((len(order), *value.shape[1:]), dtype=value.dtype)
                    out[key][idx] = value.cpu()
        return out, recordings, env_steps, wall

    def _run_batch(
        self,
        policy: Policy,
        trials: _Trials,
        record: bool,
        thresholds: tuple[float, ...],
        fallen: FallenTest | None,
    ) -> dict:
        """Roll out n <= N trials from their clip starts (dropped and settled as ``fallen`` says
        where ``trials.drop_qpos`` is given): per-trial sums, flags and recovery steps, (n, ...)
        tensors, and with ``record`` their "recordings", n (robot qpos, reference qpos) (T, nq)."""
        env, N, n = self.env, self.env.num_envs, len(trials)
        dev, dt = env.device, env.step_dt
        ids = torch.arange(N, device=dev)

        def pad(x: torch.Tensor | None, fill=None) -> torch.Tensor | None:
            """(n, ...) -> (N, ...) on the env's device; padding envs repeat the first trial (or
            take ``fill``) and are never scored."""
            if x is None:
                return None
            rest = (
                x[:1].expand(N - n, *x.shape[1:])
                if fill is None
                else torch.full((N - n, *x.shape[1:]), fill)
            )
            return torch.cat([x, rest.to(x.dtype)]).to(dev)

        start, steps = pad(trials.start), pad(trials.steps, 0)
        env.reset(ids, start_frames=start)
        obs = env.get_observations()
        extra: dict = {}
        if trials.drop_qpos is not None:
            settled_q, _, bad = drop_and_settle(
                env.backend,
                pad(trials.drop_qpos),
                fallen.clearance,
                round(fallen.settle_s / dt),
                env.decimation,
            )
            obs = env.compute_observations(env.robot_tracking_state(), env.reference(env.frame))
            g = projected_gravity(settled_q[:, 3:7])[:n].cpu()
            axis = g.abs().argmax(-1)
            extra["pose"] = [
                ("front" if gx > 0 else "back") if a == 0 else "side" if a == 1 else "upright"
                for a, gx in zip(axis.tolist(), g[:, 0].tolist())
            ]
            extra["start_height"] = settled_q[:n, 2]
            extra["settle_diverged"] = bad[:n]

        sums = torch.zeros(
            N, 4, dtype=torch.float64, device=dev
        )  # e_pos, e_q, e_qd, e_acc summed over steps
        scored = torch.zeros(N, dtype=torch.long, device=dev)
        max_dz = torch.zeros(N, device=dev)
        diverged_at = torch.full((N,), -1, dtype=torch.long, device=dev)
        robot, ref = env.robot_tracking_state(), env.reference(env.frame)
        prev_v, prev_v_ref = robot.joint_vel.clone(), ref.tracking.joint_vel.clone()
        watch = trials.window is not None
        if watch:
            event, window = pad(trials.event), pad(trials.window, 0)
            tracker = RecoveryTracker(N, thresholds, dev)
            e_pos = keypoint_error(robot.body_pos, ref.tracking.body_pos)
            start_err = e_pos.clone()
            if trials.drop_qpos is not None:  # the fallen state itself is step 0 of the window
                tracker.update(e_pos, torch.zeros_like(event), window > 0)
        if trials.push_vel is not None:
            push_vel = pad(trials.push_vel)
        frames = [self._qpos_pair(ref)] if record else []

        for k in range(1, int(trials.steps.max()) + 1):
            with torch.inference_mode():
                actions = policy(obs)
            if trials.push_vel is not None:
                hit = ((k == event + 1) & (window > 0)).nonzero().squeeze(-1)
                if len(hit):
                    env.backend.push(hit, push_vel[hit], torch.zeros(len(hit), 3, device=dev))
            obs, _, dones, _ = env.step(actions.to(dev))
            # With no PT, no episode cap and no clip end, a done is diverged physics (env reset it).
            live = (k <= steps) & (diverged_at < 0)
            diverged_at[dones & live] = k
            live &= ~dones
            robot, ref = env.robot_tracking_state(), env.reference(env.frame)
            e_pos = keypoint_error(robot.body_pos, ref.tracking.body_pos)
            v, v_ref = robot.joint_vel, ref.tracking.joint_vel
            err = torch.stack(
                [
                    e_pos,
                    (robot.joint_pos - ref.tracking.joint_pos).abs().mean(-1),
                    (v - v_ref).abs().mean(-1),
                    ((v - prev_v) - (v_ref - prev_v_ref)).abs().mean(-1) / dt,
                ],
                dim=1,
            )
            sums += torch.where(live[:, None], err.double(), 0.0)
            scored += live
            dz = (ref.root_pos[:, 2] - env.backend.qpos[:, 2]).abs()
            max_dz = torch.where(live, torch.maximum(max_dz, dz), max_dz)
            if watch:
                j = k - event
                tracker.update(e_pos, j, live & (j >= 1) & (j <= window))
                start_err = torch.where(j == 0, e_pos, start_err)
            if record:
                frames.append(self._qpos_pair(ref))
            prev_v, prev_v_ref = v.clone(), v_ref.clone()
            # Keep every frame index inside its clip (class docstring). Only envs that are done
            # with scoring restart: those at their clip's end and diverged ones.
            restart = self._last_frame[env.frame] | dones
            if k < int(trials.steps.max()) and bool(restart.any()):
                r = restart.nonzero().squeeze(-1)
                env.reset(r, start_frames=start[r])
                obs = env.get_observations()

        out = {
            "sums": sums[:n],
            "scored": scored[:n],
            "max_dz": max_dz[:n],
            "diverged_at": diverged_at[:n],
            **extra,
        }
        if watch:
            ended = (diverged_at >= 0) & (diverged_at <= event + window)
            if "settle_diverged" in extra:
                ended[:n] |= extra.pop("settle_diverged")
            out.update(
                event=event[:n],
                window=window[:n],
                exceeded_at=tracker.exceeded_at[:n],
                recovered_at=tracker.recovered_at[:n],
                peak=tracker.peak[:n],
                low=tracker.low[:n],
                start_err=start_err[:n],
                ended=ended[:n],
            )
            out.pop("settle_diverged", None)
        if record:
            robot_q, ref_q = (torch.stack(x, dim=1).cpu() for x in zip(*frames))
            out["recordings"] = [
                (robot_q[i, : T + 1], ref_q[i, : T + 1])
                for i, T in enumerate(trials.steps.tolist())
            ]
        return out

    def _qpos_pair(self, ref) -> tuple[torch.Tensor, torch.Tensor]:
        q_ref = torch.cat([ref.root_pos, ref.root_quat, ref.tracking.joint_pos], dim=1)
        return self.env.backend.qpos.clone(), q_ref

    def _clip_result(self, out: dict, i: int, name: str, frames: int, trial: int) -> ClipResult:
        return ClipResult.from_sums(
            name,
            trial,
            frames,
            int(out["scored"][i]),
            out["sums"][i].tolist(),
            float(out["max_dz"][i]),
            int(out["diverged_at"][i]) >= 0,
            self.success_height,
        )

    def _recovery_trial(
        self, out: dict, i: int, name: str, trial: int, kind: str, thresholds: tuple[float, ...]
    ) -> RecoveryTrial:
        dt = self.env.step_dt
        keys = [f"{t:g}" for t in thresholds]
        ended = bool(out["ended"][i])

        def seconds(steps: int, valid: bool = True) -> float | None:
            return steps * dt if steps >= 0 and valid else None

        return RecoveryTrial(
            clip=name,
            trial=trial,
            kind=kind,
            event_time_s=int(out["event"][i]) * dt,
            window_s=int(out["window"][i]) * dt,
            start_error_m=float(out["start_err"][i]),
            peak_error_m=float(out["peak"][i]),
            min_error_m=float(out["low"][i]),
            diverged=ended,
            exceeded_s={k: seconds(int(out["exceeded_at"][i, j])) for j, k in enumerate(keys)},
            recovered_s={
                k: seconds(int(out["recovered_at"][i, j]), not ended) for j, k in enumerate(keys)
            },
        )


@contextlib.contextmanager
def _single_threaded_torch():
    """Torch on one thread while the physics pool has the cores: the rollout's tensors are a few
    hundred rows, too small to gain from intra-op threads, and OpenMP's barriers against busy cores
    made such small matmuls hundreds of times slower on a 2-core machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


# ------------------------------------------------------------------------- training probe
class RecoveryProbe:
    """A small push-recovery and fallen-start test of the policy being trained, for TensorBoard.

    Called with the runner's policy (observations -> deterministic actions, e.g.
    ``runner.alg.get_policy()``), it runs ``cfg.push_trials`` pushes of ``cfg.push_speed`` m/s and
    ``cfg.fallen_trials`` fallen starts on each of ``cfg.clips`` clips (drawn once, seeded, among
    those long enough for both tests, so every call tests the same trials) in its own
    deterministic env, and returns scalars named ``recovery/...``: per threshold the recovered
    and never-exceeded rates and the mean time to recover (s), and the fallen starts' got-up rate
    and mean time to get up. The training env, its random streams and the global torch generator
    are left untouched.
    """

    def __init__(
        self,
        cfg: RecoveryProbeCfg,
        env_cfg: EnvCfg,
        motions: str | MotionLibrary,
        device: str | torch.device = "cpu",
    ):
        self.cfg, self.env_cfg, self.motions, self.device = cfg, env_cfg, motions, device
        self._evaluator: Evaluator | None = None
        self._clip_ids: list[int] = []

    def _tests(self) -> tuple[PushTest, FallenTest]:
        c = self.cfg
        return (
            PushTest(
                c.push_speed,
                thresholds=tuple(c.thresholds),
                trials=c.push_trials,
                seed=c.seed,
                min_window_s=c.min_window_s,
            ),
            FallenTest(
                c.fallen_trials,
                window_s=c.fallen_window_s,
                threshold=max(c.thresholds),
                seed=c.seed,
                min_window_s=c.min_window_s,
            ),
        )

    def _setup(self) -> Evaluator:
        c = self.cfg
        n = max(c.push_trials, c.fallen_trials) * c.clips
        self._evaluator = ev = Evaluator(
            self.env_cfg, self.motions, max(n, 1), threads=c.threads or None, device=self.device
        )
        push, fallen = self._tests()
        dt = ev.env.step_dt
        eligible = [
            i
            for i, clip in enumerate(ev.env.clips)
            if push.schedule(clip.length, dt)[1] >= 0 and fallen.window(clip.length, dt) >= 0
        ]
        if not eligible:
            raise ValueError(
                f"recovery probe: no clip of {ev.env.library_path} is long enough ("
                f"{push.requirement(dt)}); lower recovery_probe.min_window_s or set "
                "recovery_probe.interval=0"
            )
        perm = torch.randperm(len(eligible), generator=torch.Generator().manual_seed(c.seed))
        self._clip_ids = sorted(eligible[i] for i in perm[: c.clips].tolist())
        return ev

    def __call__(self, policy: Policy) -> dict[str, float]:
        c = self.cfg
        ev = self._evaluator or self._setup()
        scalars: dict[str, float] = {}
        push, fallen = self._tests()
        if c.push_trials > 0:
            trials = ev.run_push(policy, push, self._clip_ids)[0]
            summary = push_summary(trials, push.thresholds)
            for key in (f"{t:g}" for t in push.thresholds):
                s = summary[key]
                scalars[f"recovery/push_recovered_{key}"] = s["recovered"]["rate"]
                scalars[f"recovery/push_never_exceeded_{key}"] = s["never_exceeded"]["rate"]
                scalars[f"recovery/push_time_to_recover_s_{key}"] = s["time_to_recover_s"]
        if c.fallen_trials > 0:
            summary = fallen_summary(
                ev.run_fallen(policy, fallen, self._clip_ids)[0], fallen.threshold
            )
            scalars["recovery/fallen_got_up"] = summary["got_up"]["rate"]
            scalars["recovery/fallen_time_to_get_up_s"] = summary["time_to_get_up_s"]
        return scalars


# ------------------------------------------------------------------------------ entry points
def evaluate_checkpoint(
    checkpoint: str | Path,
    motions: str | Path | None = None,
    *,
    clips: list[str] | None = None,
    push: PushTest | None = None,
    fallen: FallenTest | None = None,
    num_envs: int = 256,
    threads: int | None = None,
    device: str = "cpu",
    backend: str = "auto",
    success_height: float = SUCCESS_HEIGHT,
    record: bool = False,
    verify: bool = True,
) -> EvalReport:
    """Evaluate a checkpoint's deterministic policy on a library (default the one it was trained
    on), all clips or the named ones: the nominal rollouts and, if asked, the push and fallen-start
    tests; see the module docstring for what is measured. ``backend`` is the physics (``auto``:
    MuJoCo Warp on a CUDA ``device``, MuJoCo on the CPU otherwise), whatever the policy was trained
    with: a policy trained on the GPU is judged on a CPU-only machine with CPU MuJoCo, not with
    Warp's slow CPU device."""
    robot = load_robot_config()
    state = read_checkpoint(checkpoint, robot)
    if motions is None:
        motions = Path(state["library_path"])
        if not motions.exists():
            raise FileNotFoundError(
                f"{checkpoint} was trained on {motions}, which is not there: pass --motions"
            )
    motions = Path(motions)
    header = MotionLibrary.open(motions, fields=())
    if header.fingerprint != state["library_fingerprint"]:
        raise LibraryError(
            motions,
            f"was written for robot {header.fingerprint}; the policy {checkpoint} was "
            f"trained on motions of robot {state['library_fingerprint']}",
        )
    names = [c.name for c in header.clips]
    clip_ids = None if not clips else [names.index(header.clip(name).name) for name in clips]
    n_clips = len(header.clips) if clip_ids is None else len(clip_ids)
    n_trials = n_clips * max(1, push.trials if push else 1, fallen.trials if fallen else 1)
    cfg = from_dict(TrainCfg, state["config"])
    cfg.env.verify_library = verify
    cfg.env.backend = backend
    evaluator = Evaluator(
        cfg.env,
        str(motions),
        max(1, min(num_envs, n_trials)),
        threads=threads,
        success_height=success_height,
        device=device,
    )
    check_compatible(state, evaluator.env, checkpoint, same_library=False)
    policy = inference_policy(state, device)
    results, trajectories, env_steps, wall = evaluator.run(
        policy, clip_ids, record=record and push is None
    )
    report = EvalReport(
        str(checkpoint),
        str(motions),
        results,
        push,
        success_height,
        wall,
        env_steps,
        fallen=fallen,
        trajectories=trajectories,
    )
    if push is not None:
        trials, skipped, traj, steps, secs = evaluator.run_push(
            policy, push, clip_ids, record=record
        )
        if not trials:
            raise ValueError(
                f"{motions}: no clip is long enough for the push test ({', '.join(skipped)}); "
                f"a clip needs {push.requirement(evaluator.env.step_dt)}"
            )
        report.push_trials, report.skipped["push"], report.trajectories = trials, skipped, traj
        report.env_steps, report.wall_s = report.env_steps + steps, report.wall_s + secs
    if fallen is not None:
        trials, skipped, steps, secs = evaluator.run_fallen(policy, fallen, clip_ids)
        if not trials:
            raise ValueError(
                f"{motions}: no clip is long enough for the fallen-start test "
                f"({', '.join(skipped)}); "
                f"a clip needs at least {fallen.min_window_s + evaluator.env.step_dt:g} s"
            )
        report.fallen_trials, report.skipped["fallen"] = trials, skipped
        report.env_steps, report.wall_s = report.env_steps + steps, report.wall_s + secs
    return report


def ghost_qpos(
    robot_qpos: torch.Tensor, ref_qpos: torch.Tensor, lateral_offset: float = 0.0
) -> torch.Tensor:
    """The reference as the policy tracks it, for drawing: (T, nq) qpos of the reference moved to
    the robot's pelvis (x, y) and heading (yaw), keeping its own height, tilt and joints, then
    ``lateral_offset`` m to the robot's left. Its bodies in the yaw-aligned root frame are the
    reference's, so what the picture shows apart is what MPBPE measures."""
    psi, psi_ref = yaw_from_quat(robot_qpos[:, 3:7]), yaw_from_quat(ref_qpos[:, 3:7])
    turn = quat_from_yaw(psi - psi_ref)
    pos = torch.cat([robot_qpos[:, :2], ref_qpos[:, 2:3]], dim=1)
    left = torch.tensor([0.0, lateral_offset, 0.0]).expand_as(pos)
    pos = pos + quat_rotate(quat_from_yaw(psi), left)
    return torch.cat([pos, quat_mul(turn, ref_qpos[:, 3:7]), ref_qpos[:, 7:]], dim=1)
