"""Closed-loop rollouts of a tracking policy: the nominal rollouts of whole clips and the recovery
trials, batched (:class:`Evaluator`).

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

Per-clip means, success and the overall table: :mod:`.report`.

Recovery tests (paper Q2; protocols and statistics in :mod:`.recovery`): pushed
rollouts (``--push``) and fallen starts (``--fallen``) run as trials of their own, apart from the
nominal rollouts above, so the tracking table is never that of a pushed robot. Push directions and
fallen poses are drawn per trial, in clip order, from generators seeded with the test's seed, and
physics and policy are deterministic: the same seed gives the same result, whatever the batching.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict

from ...motionlib.library import MotionLibrary
from ..env import TrackingEnv
from ..env.config import EnvCfg, ResetCfg
from ..env.sampling import keypoint_error
from ..physics import PhysicsBackend, drop_and_settle
from ..torch_math import projected_gravity
from .recovery import FallenTest, PushTest, RecoveryTracker, RecoveryTrial, fallen_drop_poses
from .report import SUCCESS_HEIGHT, ClipResult

Policy = Callable[[TensorDict], torch.Tensor]
"""Observations (TensorDict with an "actor" group, (N, obs) each) -> actions (N, J)."""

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
