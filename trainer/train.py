"""PPO training of the tracking policy: rsl-rl's ``OnPolicyRunner`` with Stubborn's bookkeeping.

:class:`StubbornRunner` keeps rsl-rl's PPO, models and rollout storage, and replaces the learning
loop's logging and checkpointing:

- checkpoints are written atomically (temp file + rename) and hold, besides rsl-rl's actor,
  critic (with their observation normalizers) and optimizer states, the number of completed
  iterations, the AdpS weights, the random generator states, the resolved configuration, the robot
  fingerprint, the library identity and the observation layout (names + sizes), so that resume
  continues everything and eval/export can refuse a mismatch (envs start fresh episodes on resume);
- TensorBoard scalars: every env log entry (reward terms, tracking errors, PT terminations per
  1000 steps, episode length, diverged-physics resets), PPO losses, sampling entropy and the
  weights of the 10 hardest segments (their names as text), env-steps/s and the time split;
- one console line per iteration; Ctrl-C saves a checkpoint and returns.

rsl-rl's own ``Logger`` is left idle (no ``log_dir``): it prints a page per iteration and records
the git state of the code, which a run here does not need.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from collections import deque
from pathlib import Path

import torch
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.utils import check_nan
from torch.utils.tensorboard import SummaryWriter

from stubborn.cli.common import console

from . import distributed
from .config import TrainCfg, dump_yaml, from_dict, to_dict
from .env import TrackingEnv
from .termination import termination_at

CHECKPOINT_VERSION = 1


def rsl_rl_config(cfg: TrainCfg) -> dict:
    """The ``train_cfg`` dict rsl-rl 5.5.1's ``OnPolicyRunner`` reads."""
    p = cfg.policy
    model = {"class_name": "MLPModel", "activation": p.activation, "obs_normalization": p.obs_normalization}
    return {
        "num_steps_per_env": cfg.runner.num_steps_per_env,
        "save_interval": cfg.runner.save_interval,
        "obs_groups": {"actor": ["actor"], "critic": ["critic"]},
        "actor": {**model, "hidden_dims": list(p.actor_hidden_dims),
                  "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": p.init_std,
                                       "std_type": "scalar"}},
        "critic": {**model, "hidden_dims": list(p.critic_hidden_dims)},
        "algorithm": {"class_name": "PPO", **to_dict(cfg.algorithm)},
        "check_for_nan": True,
    }


class CheckpointMismatch(ValueError):
    """A checkpoint does not belong to this robot, library or observation layout."""


class StubbornRunner(OnPolicyRunner):
    """rsl-rl's on-policy runner with atomic, self-describing checkpoints and Stubborn's logs.

    ``current_learning_iteration`` counts completed iterations: a checkpoint written after
    iteration k (0-based) holds k + 1, and a resumed run starts there.
    """

    def __init__(self, env: TrackingEnv, cfg: TrainCfg, run_dir: str | os.PathLike | None):
        self.train_cfg = cfg
        self.run_dir = Path(run_dir) if run_dir is not None else None
        super().__init__(env, rsl_rl_config(cfg), log_dir=None, device=cfg.runner.device)
        self.env: TrackingEnv
        self.writer: SummaryWriter | None = None
        self.iteration_times: dict[str, float] = {}
        """Seconds of the last iteration: collect (env + policy), env (env.step only), update."""
        self.reward_buffer: deque[float] = deque(maxlen=100)
        self.length_buffer: deque[float] = deque(maxlen=100)
        """Returns and lengths of the last 100 finished episodes."""
        self.episode_reward = torch.zeros(env.num_envs, device=self.device)
        self.episode_length = torch.zeros(env.num_envs, device=self.device)
        self.recovery_probe = None
        """Called every ``recovery_probe.interval`` iterations with the policy -> scalars to log."""
        self._record_learning_rates()

    def _record_learning_rates(self) -> None:
        """Keep the learning rate of every optimizer step of an update.

        rsl-rl's adaptive schedule changes the rate before each mini-batch (x1.5 while the KL to
        the pre-update policy is below desired_kl / 2, /1.5 above 2 desired_kl). That KL grows over
        the update's epochs, so the rate typically climbs and then falls back to its floor (1e-5)
        by the last mini-batch: the last value alone, which rsl-rl reports, says little.
        """
        self.update_learning_rates: list[float] = []
        optimizer = self.alg.optimizer
        step = optimizer.step

        def step_and_record(*args, **kwargs):
            self.update_learning_rates.append(optimizer.param_groups[0]["lr"])
            return step(*args, **kwargs)

        optimizer.step = step_and_record

    def _configure_multi_gpu(self) -> None:
        distributed.configure_runner(self)  # the process group is made by distributed.init

    # ------------------------------------------------------------------------------- training
    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        """Run ``num_learning_iterations`` more PPO iterations, or fewer if ``runner.max_minutes`` runs
        out; then write a checkpoint (Ctrl-C: checkpoint and return). ``init_at_random_ep_len`` is
        rsl-rl's signature only: episodes here already start at AdpS-sampled frames."""
        env, alg = self.env, self.alg
        if self.run_dir is not None and self.writer is None:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self.writer = SummaryWriter(log_dir=str(self.run_dir), flush_secs=10)
        start_it = self.current_learning_iteration
        total_it = start_it + num_learning_iterations
        obs = env.get_observations().to(self.device)
        alg.train_mode()
        ep_reward, ep_length = self.episode_reward, self.episode_length
        steps = self.cfg["num_steps_per_env"]
        budget = self.train_cfg.runner.max_minutes
        deadline = time.monotonic() + 60.0 * budget if budget > 0 else float("inf")
        update_threads = torch.get_num_threads()
        try:
            for it in range(start_it, total_it):
                env.termination = termination_at(self.train_cfg.env.termination, it)
                # Collection works on small tensors: torch's intra-op threads would only spin
                # against the physics threads (measured: env.step 25% slower with 2 of them).
                torch.set_num_threads(1)
                t_start = time.perf_counter()
                env_time = 0.0
                logs: dict[str, list[torch.Tensor]] = {}
                with torch.inference_mode():
                    for _ in range(steps):
                        actions = alg.act(obs)
                        t_env = time.perf_counter()
                        obs, rewards, dones, extras = env.step(actions.to(env.device))
                        env_time += time.perf_counter() - t_env
                        check_nan(obs, rewards, dones)
                        obs, rewards, dones = obs.to(self.device), rewards.to(self.device), dones.to(self.device)
                        alg.process_env_step(obs, rewards, dones, extras)
                        for key, value in extras["log"].items():
                            logs.setdefault(key, []).append(torch.as_tensor(value, dtype=torch.float32,
                                                                            device=self.device))
                        ep_reward += rewards
                        ep_length += 1
                        done_ids = dones.nonzero().squeeze(-1)
                        if len(done_ids):
                            self.reward_buffer.extend(ep_reward[done_ids].tolist())
                            self.length_buffer.extend(ep_length[done_ids].tolist())
                            ep_reward[done_ids] = 0.0
                            ep_length[done_ids] = 0.0
                    t_collect = time.perf_counter()
                    alg.compute_returns(obs)
                torch.set_num_threads(update_threads)
                self.update_learning_rates.clear()
                loss = alg.update()
                t_end = time.perf_counter()
                self.current_learning_iteration = it + 1
                self.iteration_times = {"collect": t_collect - t_start, "env": env_time, "update": t_end - t_collect}
                self._log(it, total_it, logs, loss, t_collect - t_start, env_time, t_end - t_collect)
                if self.run_dir is not None and (it + 1) % self.cfg["save_interval"] == 0:
                    self.save(self.run_dir / f"model_{it + 1}.pt")
                every = self.train_cfg.recovery_probe.interval
                if self.recovery_probe is not None and every > 0 and (it + 1) % every == 0:
                    scalars = self.recovery_probe(self.alg.get_policy())
                    for key, value in scalars.items():
                        if self.writer is not None:
                            self.writer.add_scalar(key, value, it)
                    line = "  ".join(f"{k.split('/')[-1]} {v:.2f}" for k, v in scalars.items())
                    console.print("  " + line, highlight=False, soft_wrap=True)
                if distributed.agree(time.monotonic() >= deadline):  # all ranks stop together
                    console.print(f"time budget of {budget:g} min spent after {it + 1} iterations")
                    break
        except KeyboardInterrupt:
            if self.run_dir is not None:
                path = self.run_dir / f"model_{self.current_learning_iteration}.pt"
                self.save(path)
                console.print(f"interrupted: saved {path} ({self.current_learning_iteration} iterations)")
            return
        finally:
            torch.set_num_threads(update_threads)
            if self.writer is not None:
                self.writer.flush()
        if self.run_dir is not None:
            self.save(self.run_dir / f"model_{self.current_learning_iteration}.pt")

    def _log(self, it: int, total_it: int, logs: dict, loss: dict, collect_s: float, env_s: float,
             update_s: float) -> None:
        env = self.env
        n_steps = self.cfg["num_steps_per_env"] * env.num_envs
        means = {k.lstrip("/"): float(torch.stack(v).mean()) for k, v in logs.items()}
        entropy = env.sampler.entropy()
        hardest = env.hardest_segments(10)
        std = float(self.alg.get_policy().output_std.mean().detach())
        mean_reward = statistics.mean(self.reward_buffer) if self.reward_buffer else float("nan")
        mean_length = statistics.mean(self.length_buffer) if self.length_buffer else float("nan")
        lrs = self.update_learning_rates or [self.alg.learning_rate]
        lr_mean = statistics.geometric_mean(lrs)
        if self.writer is not None:
            w = self.writer
            for key, value in means.items():
                w.add_scalar(key, value, it)
            for key, value in loss.items():
                w.add_scalar(f"loss/{key}", value, it)
            w.add_scalar("loss/learning_rate", self.alg.learning_rate, it)
            w.add_scalar("loss/learning_rate_mean", lr_mean, it)
            w.add_scalar("loss/learning_rate_max", max(lrs), it)
            w.add_scalar("policy/mean_std", std, it)
            w.add_scalar("perf/env_steps_per_s", n_steps / collect_s, it)
            w.add_scalar("perf/env_step_time_s", env_s, it)
            w.add_scalar("perf/collection_time_s", collect_s, it)
            w.add_scalar("perf/update_time_s", update_s, it)
            w.add_scalar("sampling/entropy", entropy, it)
            for rank, (_, _, weight) in enumerate(hardest):
                w.add_scalar(f"sampling/hardest_{rank}_weight", weight, it)
            w.add_text("sampling/hardest_segments", "\n".join(
                f"{rank + 1}. {name} frame {frame}: weight {weight:.3f}"
                for rank, (name, frame, weight) in enumerate(hardest)), it)
            if self.reward_buffer:
                w.add_scalar("train/mean_reward", mean_reward, it)
                w.add_scalar("train/mean_episode_length", mean_length, it)
        console.print(
            f"it {it + 1}/{total_it}  {n_steps / collect_s:,.0f} steps/s "
            f"(collect {collect_s:.2f}s, env {env_s:.2f}s, update {update_s:.2f}s)  "
            f"reward {mean_reward:.3f}  ep len {mean_length:.0f}  "
            f"e_kp {means.get('tracking/keypoint_error', float('nan')):.3f} m  "
            f"PT/1k {means.get('termination/pt_per_1000_steps', 0.0):.2f}  "
            f"AdpS H {entropy:.3f}  lr {lr_mean:.1e} (max {max(lrs):.0e})  std {std:.2f}",
            highlight=False, soft_wrap=True,
        )

    # ---------------------------------------------------------------------------- checkpoints
    def checkpoint_dict(self) -> dict:
        env = self.env
        state = self.alg.save()
        state.update({
            "checkpoint_version": CHECKPOINT_VERSION,
            "iter": self.current_learning_iteration,
            "infos": None,
            "sampler": env.sampler.state_dict(),
            "config": to_dict(self.train_cfg),
            "obs_layout": env.obs_layout,
            "robot_fingerprint": env.robot.fingerprint,
            "library_fingerprint": env.library_fingerprint,
            "library_id": env.library_id,
            "library_path": env.library_path,
            "library_frames": env.num_frames,
            "joint_names": list(env.robot.joint_names),
            "num_diverged": env.num_diverged,
            "rng": {"torch": torch.get_rng_state(), "env": env.gen.get_state()},
        })
        return state

    def save(self, path: str | os.PathLike, infos: dict | None = None) -> None:
        """Write the checkpoint atomically: a crash never leaves a truncated file at ``path``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = self.checkpoint_dict()
        state["infos"] = infos
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            torch.save(state, tmp)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    def load(self, path: str | os.PathLike, load_cfg: dict | None = None, strict: bool = True,
             map_location: str | None = None) -> dict:
        """Restore networks, optimizer, iteration count and AdpS weights from a checkpoint."""
        state = load_checkpoint(path, map_location=map_location or self.device)
        check_compatible(state, self.env, path)
        self.alg.load(state, load_cfg, strict)
        self.current_learning_iteration = int(state["iter"])
        self.env.sampler.load_state_dict(state["sampler"])
        self.env.num_diverged = int(state["num_diverged"])
        # The random streams continue; the envs themselves start fresh episodes (as in rsl-rl).
        torch.set_rng_state(state["rng"]["torch"].cpu())
        self.env.gen.set_state(state["rng"]["env"].cpu())
        return state


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read a Stubborn checkpoint (raises ValueError for anything else)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    state = torch.load(path, map_location=map_location, weights_only=False)
    if not isinstance(state, dict) or "checkpoint_version" not in state:
        raise CheckpointMismatch(f"{path}: not a Stubborn checkpoint")
    if state["checkpoint_version"] != CHECKPOINT_VERSION:
        raise CheckpointMismatch(f"{path}: checkpoint version {state['checkpoint_version']}, "
                                 f"this Stubborn reads {CHECKPOINT_VERSION}")
    return state


def check_compatible(state: dict, env: TrackingEnv, path: str | os.PathLike, same_library: bool = True) -> None:
    """Refuse a checkpoint made for another robot or observation layout; with ``same_library``
    (resume: the AdpS weights are per library frame) also one trained on another library."""
    if state["robot_fingerprint"] != env.robot.fingerprint:
        raise CheckpointMismatch(f"{path}: trained for robot {state['robot_fingerprint']}, "
                                 f"this robot is {env.robot.fingerprint}")
    layout = {k: [tuple(t) for t in v] for k, v in state["obs_layout"].items()}
    if layout != env.obs_layout:
        raise CheckpointMismatch(f"{path}: observation layout differs from this env's")
    if same_library and state["library_id"] != env.library_id:
        raise CheckpointMismatch(f"{path}: trained on {state['library_path']} ({state['library_frames']} frames); "
                                 f"its AdpS weights do not fit {env.library_path} ({env.num_frames} frames)")


def train(cfg: TrainCfg, resume: str | os.PathLike | None = None) -> StubbornRunner:
    """Train (or resume) until ``cfg.runner.max_iterations`` iterations are completed."""
    cfg.validate()
    if cfg.runner.torch_threads > 0:
        torch.set_num_threads(cfg.runner.torch_threads)
    # torchrun: one process per device, own envs and seed; rank 0 alone writes (distributed.py).
    rank = distributed.current_rank()
    cfg.runner.device = distributed.rank_device(cfg.runner.device, rank)
    distributed.init(cfg.runner.device, rank)
    seed = cfg.runner.seed + rank.rank
    torch.manual_seed(seed)
    env = TrackingEnv(cfg.env, cfg.motions, device=cfg.runner.device, seed=seed)
    run_dir = Path(cfg.run_dir) if rank.is_main else None
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.yaml").write_text(dump_yaml(cfg))
    runner = StubbornRunner(env, cfg, run_dir)
    if cfg.recovery_probe.interval > 0:
        from .evaluate import RecoveryProbe  # evaluate imports this module

        runner.recovery_probe = RecoveryProbe(cfg.recovery_probe, cfg.env, cfg.motions,
                                              device=cfg.runner.device)
    if resume is not None:
        runner.load(resume)
        console.print(f"resumed {resume} at iteration {runner.current_learning_iteration}")
    distributed.sync_start(runner, seed, rank)
    remaining = cfg.runner.max_iterations - runner.current_learning_iteration
    if remaining > 0:
        runner.learn(remaining)
    return runner


def config_from_checkpoint(path: str | os.PathLike) -> TrainCfg:
    """The resolved configuration a checkpoint was trained with."""
    return from_dict(TrainCfg, load_checkpoint(path)["config"])
