"""Closed-loop evaluation of a tracking policy: per-clip tracking metrics and the push-recovery test.

Setting. Every clip is played once from its first frame to its last, one env per clip, many clips
in parallel, in the MuJoCo CPU backend with nominal physics: no domain randomization, no action
delay, no observation noise, no random pushes and no termination (neither PT nor hard: a fall stays
in the averages). The robot starts exactly in the reference state of the clip's first frame (root
pose and velocity, joint positions and velocities; no reset noise) and is driven by the
deterministic policy (the mean of rsl-rl's Gaussian, the runner's inference policy). After policy
step k = 1 .. T-1 (20 ms each; the library runs at the policy rate, one frame per step) the robot is
compared with reference frame k of the clip (T frames).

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

Recovery test (paper, Q2 ablation). Just before step k_p + 1, k_p = round(push_time / 0.02 s), the
root's linear velocity gets v (cos theta, sin theta, 0) m/s added (world frame; v = 5 m/s in the
paper), theta ~ U[0, 2 pi) drawn per trial from a generator seeded with ``seed``, in clip order, so
the same seed gives the same directions and (policy and physics being deterministic) the same
result. Over the window of W = round(window / 0.02 s) steps after the push (default 4 s, the
paper's recovery time t_rec), for each threshold theta_e (0.15 m strict, 0.25 m moderate) on e_pos:

- r = max{ j in 1..W : e_pos(k_p + j) >= theta_e }, or 0 if the error never reaches theta_e: the
  error stays below the threshold from step r + 1 after the push to the end of the window;
- recovered iff r <= W - H (tracking re-established for at least the last H steps of the window,
  default 0.5 s) and the simulation did not diverge before the window's end;
- success rate = recovered / trials; mean recovery steps = mean r over the recovered trials.

Only clips with T - 1 >= k_p + W frames take part in the recovery test.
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
from rsl_rl.models import MLPModel
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from stubborn.motionlib.library import LibraryError, MotionLibrary
from stubborn.motionlib.robot import RobotConfig, load_robot_config

from .backend import PhysicsBackend
from .config import EnvCfg, ResetCfg, TrainCfg, from_dict
from .env import TrackingEnv, obs_layout
from .sampling import keypoint_error
from .torch_math import quat_from_yaw, quat_mul, quat_rotate, yaw_from_quat
from .train import CheckpointMismatch, check_compatible, load_checkpoint, rsl_rl_config

Policy = Callable[[TensorDict], torch.Tensor]
"""Observations (TensorDict with an "actor" group, (N, obs) each) -> actions (N, J)."""

SUCCESS_HEIGHT = 0.25
"""m: pelvis height error below which a clip counts as tracked (PT's theta_pos)."""
_NEVER = 1 << 40  # an episode cap no clip reaches


# ------------------------------------------------------------------------------------ policies
def read_checkpoint(path: str | Path, robot: RobotConfig | None = None) -> dict:
    """A Stubborn checkpoint whose robot and actor observations are this Stubborn's.

    Raises :class:`CheckpointMismatch` (a ValueError) for a file that is no Stubborn checkpoint, a
    checkpoint of another robot, or one whose policy reads another observation layout.
    """
    robot = robot or load_robot_config()
    try:
        state = load_checkpoint(path)
    except (ValueError, OSError):
        raise
    except Exception as exc:  # torch.load on arbitrary bytes raises anything from UnpicklingError to RuntimeError
        raise CheckpointMismatch(f"{path}: not a Stubborn checkpoint ({type(exc).__name__}: {exc})") from None
    if state["robot_fingerprint"] != robot.fingerprint:
        raise CheckpointMismatch(f"{path}: trained for robot {state['robot_fingerprint']}, this robot is "
                                 f"{robot.fingerprint} ({robot.name})")
    saved = [tuple(t) for t in state["obs_layout"]["actor"]]
    expected = obs_layout(robot.num_joints, len(robot.tracked_bodies), 0)["actor"]
    if saved != expected:
        raise CheckpointMismatch(f"{path}: the policy reads observations {_layout_str(saved)}; this Stubborn "
                                 f"builds {_layout_str(expected)}")
    return state


def _layout_str(layout) -> str:
    return ", ".join(f"{name}({n})" for name, n in layout)


def inference_policy(state: dict, device: str | torch.device = "cpu") -> MLPModel:
    """The checkpoint's actor (rsl-rl ``MLPModel``, observation normalizer included) in eval mode;
    called on observations it returns the deterministic action (the Gaussian's mean)."""
    cfg = from_dict(TrainCfg, state["config"])
    actor_class, actor_cfg = resolve_class(rsl_rl_config(cfg)["actor"])
    obs_dim = sum(n for _, n in state["obs_layout"]["actor"])
    probe = TensorDict({"actor": torch.zeros(1, obs_dim)}, batch_size=[1])
    actor = actor_class(probe, {"actor": ["actor"]}, "actor", len(state["joint_names"]), **actor_cfg)
    actor.load_state_dict(state["actor_state_dict"])
    return actor.to(device).eval()


# ---------------------------------------------------------------------------------- settings
@dataclass
class PushTest:
    """The recovery test (module docstring)."""

    speed: float
    """m/s added to the root's horizontal velocity."""
    time_s: float = 1.0
    """When, after the clip's first frame, s."""
    window_s: float = 4.0
    """Recovery window after the push, s (paper: t_rec = 4 s)."""
    hold_s: float = 0.5
    """How long the error must stay below a threshold at the window's end, s."""
    thresholds: tuple[float, ...] = (0.15, 0.25)
    """Thresholds on the body position error e_pos, m (paper: 0.15 strict, 0.25 moderate)."""
    trials: int = 1
    """Pushes per clip, each in its own random direction."""
    seed: int = 0

    def validate(self) -> None:
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"push speed must be a non-negative number of m/s, got {self.speed}")
        if not (self.time_s >= 0 and self.window_s > 0 and 0 <= self.hold_s < self.window_s):
            raise ValueError("push: need time >= 0, window > 0 and 0 <= hold < window (seconds)")
        if not self.thresholds or min(self.thresholds) <= 0:
            raise ValueError("push: thresholds must be positive distances in metres")
        if self.trials < 1:
            raise ValueError("push: trials must be at least 1")


def eval_env_cfg(cfg: EnvCfg, num_envs: int, threads: int | None = None) -> EnvCfg:
    """The training env configuration with everything random or terminating switched off."""
    cfg = copy.deepcopy(cfg)
    cfg.num_envs = num_envs
    cfg.nthread = threads or cfg.nthread
    cfg.episode_length = cfg.sampling.t_max = _NEVER
    cfg.obs_noise.enabled = False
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
    """One trial (one clip, or one push of a clip) of an evaluation; units as in the column names."""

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
    push_direction_deg: float | None = None
    push_peak_error_m: float | None = None
    """Largest e_pos over the recovery window."""
    recovery_steps: dict[str, int | None] | None = None
    """Per threshold (key e.g. "0.15"): r if recovered, None if not; the whole field is None when
    there was no push or the clip is too short for the window."""


@dataclass
class EvalReport:
    checkpoint: str
    library: str
    clips: list[ClipResult]
    push: PushTest | None
    success_height_m: float
    wall_s: float
    """Seconds of closed-loop simulation (env setup excluded)."""
    env_steps: int
    """Env steps simulated, padding and finished envs of a batch included."""
    trajectories: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(default_factory=dict, repr=False)
    """With ``record``: clip name -> (robot qpos (T, 7 + J), reference qpos (T, 7 + J)), world frame."""

    METRICS = ("mpbpe_mm", "mpjpe_mrad", "mpjve_mrad_s", "delta_acc_rad_s2")

    def overall(self) -> dict:
        """Mean and std over clips of each metric, the success rate and the recovery statistics."""
        out: dict = {"clips": len(self.clips)}
        for key in self.METRICS:
            vals = torch.tensor([getattr(c, key) for c in self.clips if c.scored_frames > 0], dtype=torch.float64)
            out[key] = float(vals.mean()) if len(vals) else float("nan")
            out[key + "_std"] = float(vals.std(unbiased=False)) if len(vals) else float("nan")
        out["success_rate"] = sum(c.success for c in self.clips) / max(len(self.clips), 1)
        if self.push is not None:
            pushed = [c for c in self.clips if c.recovery_steps is not None]
            out["push_trials"] = len(pushed)
            for thr in _threshold_keys(self.push):
                steps = [c.recovery_steps[thr] for c in pushed if c.recovery_steps[thr] is not None]
                out[f"recovery_rate_{thr}"] = len(steps) / len(pushed) if pushed else float("nan")
                out[f"recovery_steps_{thr}"] = sum(steps) / len(steps) if steps else float("nan")
        return out

    def speed(self) -> dict:
        frames = sum(c.scored_frames for c in self.clips)
        return {"wall_s": self.wall_s, "env_steps": self.env_steps, "scored_frames": frames,
                "env_steps_per_s": self.env_steps / self.wall_s, "clips_per_s": len(self.clips) / self.wall_s}

    def to_dict(self) -> dict:
        return {
            "checkpoint": self.checkpoint,
            "library": self.library,
            "settings": {"success_height_m": self.success_height_m,
                         "push": dataclasses.asdict(self.push) if self.push else None},
            "overall": self.overall(),
            "clips": [dataclasses.asdict(c) for c in self.clips],
            "speed": self.speed(),
        }

    def to_json(self) -> str:
        # NaN (a clip with nothing scored) is written as null: strict JSON has no NaN.
        return json.dumps(_nan_to_none(self.to_dict()), indent=2)

    def to_csv(self) -> str:
        """One row per trial; recovery columns per threshold when there was a push."""
        thresholds = _threshold_keys(self.push) if self.push else []
        fields = [f.name for f in dataclasses.fields(ClipResult) if f.name != "recovery_steps"]
        header = fields + [f"recovered_{t}" for t in thresholds] + [f"recovery_steps_{t}" for t in thresholds]
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(header)
        for c in self.clips:
            rec = c.recovery_steps
            row = [getattr(c, f) for f in fields]
            row += ["" if rec is None else rec[t] is not None for t in thresholds]
            row += ["" if rec is None or rec[t] is None else rec[t] for t in thresholds]
            writer.writerow(["" if v is None else v for v in row])
        return buf.getvalue()


def _threshold_keys(push: PushTest) -> list[str]:
    return [f"{t:g}" for t in push.thresholds]


def _nan_to_none(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return x


# ---------------------------------------------------------------------------------- rollouts
class Evaluator:
    """Batched closed-loop rollouts of whole clips, one env per trial (module docstring).

    ``TrackingEnv.step`` times an episode out, and resets it, when its reference reaches the last
    frame of its clip, before the caller can read that state. The evaluator scores the last frame
    too, so it tells the env that no frame ends a clip (``env.frames_left``, read only for that
    time-out once the env is built) and restarts, itself, every env that sits on the last frame of
    its clip: every env's frame index stays inside its clip, and a finished clip's env idles, unscored,
    until the longest clip of its batch is done.

    Args:
        env_cfg: the training env configuration (made deterministic by :func:`eval_env_cfg`).
        motions: library path, or an opened :class:`MotionLibrary` (see :class:`TrackingEnv`).
        num_envs: parallel envs; trials run in batches of this size, sorted by clip length.
        threads: physics threads (default the configuration's).
        backend: physics for ``num_envs`` envs (default MuJoCo CPU).
        success_height: pelvis height error bound of a successful clip, m.
    """

    def __init__(self, env_cfg: EnvCfg, motions: str | MotionLibrary, num_envs: int, *,
                 threads: int | None = None, backend: PhysicsBackend | None = None,
                 success_height: float = SUCCESS_HEIGHT):
        self.env = env = TrackingEnv(eval_env_cfg(env_cfg, num_envs, threads), motions, backend=backend)
        self._last_frame = env.frames_left == 0
        env.frames_left = torch.ones_like(env.frames_left)
        self.success_height = success_height

    def run(self, policy: Policy, clip_ids: list[int] | None = None, push: PushTest | None = None,
            record: bool = False) -> tuple[list[ClipResult], dict, int, float]:
        """Evaluate ``policy`` on clips ``clip_ids`` (indices into ``env.clips``, default all).

        Returns the per-trial results (in clip order, then trial), the recorded trajectories
        (``record``: clip name -> (robot qpos (T, nq), reference qpos (T, nq)), first trial), the
        env steps simulated and the wall time of the rollouts (s).
        """
        env = self.env
        clip_ids = list(range(len(env.clips))) if clip_ids is None else list(clip_ids)
        trials = 1 if push is None else push.trials
        clip_of = torch.tensor(clip_ids).repeat_interleave(trials)
        starts = torch.tensor([env.clips[c].start for c in clip_of.tolist()])
        lengths = torch.tensor([env.clips[c].length for c in clip_of.tolist()])
        theta = None
        if push is not None:
            push.validate()
            theta = 2 * math.pi * torch.rand(len(clip_of), generator=torch.Generator().manual_seed(push.seed))
        # Batches of similar lengths: a batch runs as long as its longest clip.
        order = torch.argsort(lengths, descending=True, stable=True)
        out: dict[str, torch.Tensor] = {}
        recordings: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
        env_steps, wall = 0, 0.0
        for lo in range(0, len(order), env.num_envs):
            idx = order[lo:lo + env.num_envs]
            t0 = time.perf_counter()
            with _single_threaded_torch():
                chunk = self._run_batch(policy, starts[idx], lengths[idx], push,
                                        None if theta is None else theta[idx], record)
            wall += time.perf_counter() - t0
            env_steps += env.num_envs * (int(lengths[idx].max()) - 1)
            for key, value in chunk.items():
                if key == "recordings":
                    recordings.update(zip(idx.tolist(), value))
                    continue
                if key not in out:
                    out[key] = torch.zeros((len(order), *value.shape[1:]), dtype=value.dtype)
                out[key][idx] = value
        results, trajectories = [], {}
        for i, c in enumerate(clip_of.tolist()):
            clip = env.clips[c]
            results.append(self._result(out, i, clip.name, clip.length, i % trials, push, theta))
            if record and i % trials == 0:
                trajectories[clip.name] = recordings[i]
        return results, trajectories, env_steps, wall

    def _run_batch(self, policy: Policy, starts: torch.Tensor, lengths: torch.Tensor, push: PushTest | None,
                   theta: torch.Tensor | None, record: bool) -> dict:
        """Roll out n <= N trials from their clip starts: per-trial sums and flags, (n, ...) tensors,
        and with ``record`` their "recordings", a list of n (robot qpos, reference qpos) (T, nq)."""
        env, N, n = self.env, self.env.num_envs, len(starts)
        dt = env.step_dt
        ids = torch.arange(N)
        # Padding envs replay the first trial's clip and are never scored (length 0).
        start = torch.cat([starts, starts[:1].expand(N - n)])
        length = torch.cat([lengths, torch.zeros(N - n, dtype=lengths.dtype)])
        env.reset(ids, start_frames=start)
        obs = env.get_observations()
        steps = int(lengths.max()) - 1

        sums = torch.zeros(N, 4, dtype=torch.float64)  # e_pos, e_q, e_qd, e_acc summed over scored steps
        scored = torch.zeros(N, dtype=torch.long)
        max_dz = torch.zeros(N)
        diverged_at = torch.full((N,), -1, dtype=torch.long)
        robot, ref = env.robot_tracking_state(), env.reference(env.frame)
        prev_v, prev_v_ref = robot.joint_vel.clone(), ref.tracking.joint_vel.clone()
        if push is not None:
            k_push = round(push.time_s / dt)
            window, hold = round(push.window_s / dt), round(push.hold_s / dt)
            thresholds = torch.tensor(push.thresholds)
            lin = torch.zeros(N, 3)
            lin[:n, 0], lin[:n, 1] = push.speed * torch.cos(theta), push.speed * torch.sin(theta)
            last_exceed = torch.zeros(N, len(thresholds), dtype=torch.long)
            peak = torch.zeros(N)
        frames = [self._qpos_pair(ref)] if record else []

        for k in range(1, steps + 1):
            with torch.inference_mode():
                actions = policy(obs)
            if push is not None and k == k_push + 1:
                env.backend.push(ids, lin, torch.zeros(N, 3))
            obs, _, dones, _ = env.step(actions)
            # With no PT, no episode cap and no clip end, a done is diverged physics (env reset it).
            live = (k < length) & (diverged_at < 0)
            diverged_at[dones & live] = k
            live &= ~dones
            robot, ref = env.robot_tracking_state(), env.reference(env.frame)
            e_pos = keypoint_error(robot.body_pos, ref.tracking.body_pos)
            v, v_ref = robot.joint_vel, ref.tracking.joint_vel
            err = torch.stack([
                e_pos,
                (robot.joint_pos - ref.tracking.joint_pos).abs().mean(-1),
                (v - v_ref).abs().mean(-1),
                ((v - prev_v) - (v_ref - prev_v_ref)).abs().mean(-1) / dt,
            ], dim=1)
            sums += torch.where(live[:, None], err.double(), 0.0)
            scored += live
            dz = (ref.root_pos[:, 2] - env.backend.qpos[:, 2]).abs()
            max_dz = torch.where(live, torch.maximum(max_dz, dz), max_dz)
            if push is not None and 1 <= k - k_push <= window:
                peak = torch.where(live, torch.maximum(peak, e_pos), peak)
                exceed = (e_pos[:, None] >= thresholds) & live[:, None]
                last_exceed = torch.where(exceed, k - k_push, last_exceed)
            if record:
                frames.append(self._qpos_pair(ref))
            prev_v, prev_v_ref = v.clone(), v_ref.clone()
            # Keep every frame index inside its clip (class docstring). Only envs that are done
            # with scoring restart: those at their clip's end and diverged ones.
            restart = self._last_frame[env.frame] | dones
            if k < steps and bool(restart.any()):
                r = restart.nonzero().squeeze(-1)
                env.reset(r, start_frames=start[r])
                obs = env.get_observations()

        out = {"sums": sums[:n], "scored": scored[:n], "max_dz": max_dz[:n], "diverged_at": diverged_at[:n]}
        if push is not None:
            eligible = lengths - 1 >= k_push + window
            ended = (diverged_at[:n] >= 0) & (diverged_at[:n] <= k_push + window)
            recovered = (last_exceed[:n] <= window - hold) & (eligible & ~ended)[:, None]
            out.update(eligible=eligible, recovered=recovered, last_exceed=last_exceed[:n], peak=peak[:n])
        if record:
            robot_q, ref_q = (torch.stack(x, dim=1) for x in zip(*frames))
            out["recordings"] = [(robot_q[i, :T], ref_q[i, :T]) for i, T in enumerate(lengths.tolist())]
        return out

    def _qpos_pair(self, ref) -> tuple[torch.Tensor, torch.Tensor]:
        q_ref = torch.cat([ref.root_pos, ref.root_quat, ref.tracking.joint_pos], dim=1)
        return self.env.backend.qpos.clone(), q_ref

    def _result(self, out: dict, i: int, name: str, frames: int, trial: int, push: PushTest | None,
                theta: torch.Tensor | None) -> ClipResult:
        n = int(out["scored"][i])
        mean = (out["sums"][i] / n).tolist() if n else [float("nan")] * 4
        max_dz = float(out["max_dz"][i])
        diverged = int(out["diverged_at"][i]) >= 0
        r = ClipResult(
            clip=name, trial=trial, frames=frames, scored_frames=n, mpbpe_mm=1000 * mean[0],
            mpjpe_mrad=1000 * mean[1], mpjve_mrad_s=1000 * mean[2], delta_acc_rad_s2=mean[3],
            max_root_height_error_m=max_dz, success=max_dz < self.success_height and not diverged, diverged=diverged,
        )
        if push is not None:
            r.push_direction_deg = math.degrees(float(theta[i]))
            if bool(out["eligible"][i]):
                r.push_peak_error_m = float(out["peak"][i])
                r.recovery_steps = {key: int(out["last_exceed"][i, j]) if bool(out["recovered"][i, j]) else None
                                    for j, key in enumerate(_threshold_keys(push))}
        return r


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


# ------------------------------------------------------------------------------ entry points
def evaluate_checkpoint(
    checkpoint: str | Path,
    motions: str | Path | None = None,
    *,
    clips: list[str] | None = None,
    push: PushTest | None = None,
    num_envs: int = 256,
    threads: int | None = None,
    success_height: float = SUCCESS_HEIGHT,
    record: bool = False,
) -> EvalReport:
    """Evaluate a checkpoint's deterministic policy on a library (default the one it was trained
    on), all clips or the named ones; see the module docstring for what is measured."""
    robot = load_robot_config()
    state = read_checkpoint(checkpoint, robot)
    if motions is None:
        motions = Path(state["library_path"])
        if not motions.exists():
            raise FileNotFoundError(f"{checkpoint} was trained on {motions}, which is not there: pass --motions")
    motions = Path(motions)
    header = MotionLibrary.open(motions, fields=())
    if header.fingerprint != state["library_fingerprint"]:
        raise LibraryError(motions, f"was written for robot {header.fingerprint}; the policy {checkpoint} was "
                           f"trained on motions of robot {state['library_fingerprint']}")
    names = [c.name for c in header.clips]
    clip_ids = None if not clips else [names.index(header.clip(name).name) for name in clips]
    n_trials = (len(header.clips) if clip_ids is None else len(clip_ids)) * (push.trials if push else 1)
    cfg = from_dict(TrainCfg, state["config"])
    evaluator = Evaluator(cfg.env, str(motions), max(1, min(num_envs, n_trials)), threads=threads,
                          success_height=success_height)
    check_compatible(state, evaluator.env, checkpoint, same_library=False)
    policy = inference_policy(state)
    results, trajectories, env_steps, wall = evaluator.run(policy, clip_ids, push=push, record=record)
    return EvalReport(str(checkpoint), str(motions), results, push, success_height, wall, env_steps, trajectories)


def ghost_qpos(robot_qpos: torch.Tensor, ref_qpos: torch.Tensor, lateral_offset: float = 0.0) -> torch.Tensor:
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
