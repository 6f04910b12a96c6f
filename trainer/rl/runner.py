"""PPO training of the tracking policy: rsl-rl's ``OnPolicyRunner``, extended where Stubborn must.

rsl-rl's ``learn()`` runs the loop (collection, returns, PPO update) unchanged. Stubborn plugs in
through rsl-rl's own extension points:

- :meth:`StubbornRunner.save` / :meth:`~StubbornRunner.load`: Stubborn checkpoints
  (:mod:`~stubborn.trainer.rl.checkpoint`), as mjlab's tracking runner overrides ``save()``;
- :class:`RunLogger`, rsl-rl's ``Logger`` which ``learn()`` calls after every env step and every
  iteration: it writes the TensorBoard scalars (every env log entry: reward terms, tracking errors,
  PT terminations per 1000 steps, episode length, diverged resets; PPO losses, learning rates,
  sampling entropy and the 10 hardest segments, env-steps/s), logs one progress line per
  iteration through :mod:`logging` (logger ``stubborn.trainer.rl.runner``), and runs the
  end-of-iteration work: checkpoints (every ``runner.save_interval`` iterations and every
  ``runner.save_minutes``; old ones pruned by ``runner.keep_last`` / ``keep_every``), the
  warm-ups (``env.termination.hard_warmup_iterations``, ``env.perturbation_warmup_iterations``),
  the time budget and the :class:`Callback` list;
- :class:`StubbornPPO`, rsl-rl's PPO with the update run on ``runner.torch_threads`` threads
  (collection on one: its tensors are small and torch's threads would spin against the physics
  threads) and the learning rate of every optimizer step recorded through torch's
  ``Optimizer.register_step_pre_hook`` (rsl-rl's adaptive schedule changes the rate before each
  mini-batch; the last value alone, which rsl-rl reports, says little).

:meth:`StubbornRunner.learn` wraps rsl-rl's ``learn()`` (it does not copy it): Ctrl-C (and SIGTERM,
which the CLI raises as a KeyboardInterrupt) and a spent time budget end training with a
checkpoint; a checkpoint or log the disk refuses ends it with a
:class:`~stubborn.motionlib.files.WriteError`. ``current_learning_iteration`` counts completed
iterations: a checkpoint written after iteration k (0-based) holds k + 1, and a resumed run starts
there. rsl-rl's own console page and git-state files are not written (its logger has no writer).
"""

from __future__ import annotations

import logging
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.runners import OnPolicyRunner
from rsl_rl.utils.logger import Logger
from torch.utils.tensorboard import SummaryWriter

from ...motionlib.files import WriteError, write_error
from ..env import TrackingEnv
from ..env.termination import termination_at
from . import checkpoint as ckpt
from . import distributed
from .config import TrainCfg, rsl_rl_config, to_dict

log = logging.getLogger(__name__)


@dataclass
class Callback:
    """Work run after every ``every``-th completed iteration, e.g. a recovery probe.

    ``fn(runner, iteration, policy)`` gets the number of completed iterations and a copy of the
    current actor (rsl-rl ``MLPModel`` in eval mode, on the runner's device: calling it on an
    observation TensorDict returns the deterministic action), so it may run its own envs without
    touching training's state; the scalars it returns are written to TensorBoard under their keys
    (e.g. ``{"recovery/push_1.0_success": 0.8}``) at that iteration.
    """

    every: int
    fn: Callable[[StubbornRunner, int, MLPModel], dict[str, float] | None]


class _BudgetSpent(Exception):
    """Raised at an iteration's end when ``runner.max_minutes`` has run out."""


class StubbornPPO(PPO):
    """rsl-rl's PPO; the update runs on ``update_threads`` torch threads (0: leave as is) and
    ``learning_rates`` holds the rate of each optimizer step of the last update."""

    update_threads: int = 0

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.learning_rates: list[float] = []
        self.optimizer.register_step_pre_hook(
            lambda opt, args, kwargs: self.learning_rates.append(opt.param_groups[0]["lr"])
        )

    def update(self) -> dict[str, float]:
        self.learning_rates.clear()
        threads = torch.get_num_threads()
        if self.update_threads > 0:
            torch.set_num_threads(self.update_threads)
        try:
            return super().update()
        finally:
            torch.set_num_threads(threads)


class RunLogger(Logger):
    """rsl-rl's ``Logger`` interface, Stubborn's bookkeeping (module docstring)."""

    def __init__(self, runner: StubbornRunner):
        super().__init__(
            log_dir=None,
            cfg=runner.cfg,
            env_cfg=runner.env.cfg,
            num_envs=runner.env.num_envs,
            is_distributed=runner.is_distributed,
            gpu_world_size=runner.gpu_world_size,
            gpu_global_rank=runner.gpu_global_rank,
            device=runner.device,
        )
        self.runner = runner
        self.tb: SummaryWriter | None = None
        self.step_logs: dict[str, list[torch.Tensor]] = {}
        self.episode_reward = torch.zeros(self.num_envs, device=self.device)
        self.episode_length = torch.zeros(self.num_envs, device=self.device)

    def open(self, run_dir: Path | None) -> None:
        # rsl-rl's rule under torchrun: only rank 0 writes (``disable_logs`` on the others).
        if run_dir is not None and self.tb is None and not self.disable_logs:
            self.tb = SummaryWriter(log_dir=str(run_dir), flush_secs=10)

    def process_env_step(self, rewards, dones, extras, intrinsic_rewards=None) -> None:
        for key, value in extras["log"].items():
            self.step_logs.setdefault(key, []).append(
                torch.as_tensor(value, dtype=torch.float32, device=self.device)
            )
        self.episode_reward += rewards
        self.episode_length += 1
        done = dones.nonzero().squeeze(-1)
        if len(done):
            self.rewbuffer.extend(self.episode_reward[done].tolist())
            self.lenbuffer.extend(self.episode_length[done].tolist())
            self.episode_reward[done] = 0.0
            self.episode_length[done] = 0.0

    def log(
        self,
        it: int,
        start_it: int,
        total_it: int,
        collect_time: float,
        learn_time: float,
        loss_dict: dict,
        learning_rate: float,
        action_std: torch.Tensor,
        rnd_weight=None,
        **_,
    ) -> None:
        """rsl-rl calls this once per iteration, after the update of iteration ``it`` (0-based)."""
        runner = self.runner
        runner.current_learning_iteration = done = it + 1
        self._write(
            it, total_it, collect_time, learn_time, loss_dict, float(action_std.detach().mean())
        )
        runner.end_iteration(done)

    def _write(self, it, total_it, collect_s, update_s, loss, std) -> None:
        env, alg = self.runner.env, self.runner.alg
        n_steps = self.cfg["num_steps_per_env"] * env.num_envs
        env_s, env.step_time_s = env.step_time_s, 0.0
        self.runner.iteration_times = {"collect": collect_s, "env": env_s, "update": update_s}
        means = {k.lstrip("/"): float(torch.stack(v).mean()) for k, v in self.step_logs.items()}
        self.step_logs.clear()
        entropy = env.sampler.entropy()
        lrs = alg.learning_rates or [alg.learning_rate]
        lr_mean = statistics.geometric_mean(lrs)
        reward = statistics.mean(self.rewbuffer) if self.rewbuffer else float("nan")
        length = statistics.mean(self.lenbuffer) if self.lenbuffer else float("nan")
        if self.tb is not None:
            w = self.tb
            for key, value in means.items():
                w.add_scalar(key, value, it)
            for key, value in loss.items():
                w.add_scalar(f"loss/{key}", value, it)
            w.add_scalar("loss/learning_rate", alg.learning_rate, it)
            w.add_scalar("loss/learning_rate_mean", lr_mean, it)
            w.add_scalar("loss/learning_rate_max", max(lrs), it)
            w.add_scalar("policy/mean_std", std, it)
            w.add_scalar("perf/env_steps_per_s", n_steps / collect_s, it)
            w.add_scalar("perf/collection_time_s", collect_s, it)
            w.add_scalar("perf/env_step_time_s", env_s, it)
            w.add_scalar("perf/update_time_s", update_s, it)
            w.add_scalar("sampling/entropy", entropy, it)
            hardest = env.hardest_segments(10)
            for rank, (_, _, weight) in enumerate(hardest):
                w.add_scalar(f"sampling/hardest_{rank}_weight", weight, it)
            w.add_text(
                "sampling/hardest_segments",
                "\n".join(
                    f"{rank + 1}. {name} frame {frame}: weight {weight:.3f}"
                    for rank, (name, frame, weight) in enumerate(hardest)
                ),
                it,
            )
            if self.rewbuffer:
                w.add_scalar("train/mean_reward", reward, it)
                w.add_scalar("train/mean_episode_length", length, it)
        if self.disable_logs:
            return
        log.info(
            "it %d/%d  %s steps/s (collect %.2fs, env %.2fs, update %.2fs)  reward %.3f  "
            "ep len %.0f  e_kp %.3f m  PT/1k %.2f  AdpS H %.3f  lr %.1e (max %.0e)  std %.2f",
            it + 1,
            total_it,
            f"{n_steps / collect_s:,.0f}",
            collect_s,
            env_s,
            update_s,
            reward,
            length,
            means.get("tracking/keypoint_error", float("nan")),
            means.get("termination/pt_per_1000_steps", 0.0),
            entropy,
            lr_mean,
            max(lrs),
            std,
        )

    def scalars(self, values: dict[str, float], iteration: int) -> None:
        if self.tb is not None:
            for key, value in values.items():
                self.tb.add_scalar(key, float(value), iteration - 1)

    def close(self) -> None:
        if self.tb is not None:
            try:
                self.tb.flush()
            except OSError as exc:
                raise self.failed(exc) from None

    def failed(self, exc: OSError) -> OSError:
        """A raw OSError in training is TensorBoard's writer thread failing (it re-raises a
        failed write on the next call): as a WriteError naming the log, the dead writer dropped.
        Others (a checkpoint's WriteError) as they are."""
        if isinstance(exc, WriteError) or self.tb is None:
            return exc
        where, self.tb = Path(self.tb.get_logdir()) / "events.out.tfevents.*", None
        return write_error(where, exc)


class StubbornRunner(OnPolicyRunner):
    """rsl-rl's on-policy runner with Stubborn checkpoints, logs and end-of-iteration work.

    Args:
        env: the training env.
        cfg: the resolved configuration.
        run_dir: where checkpoints and TensorBoard logs go (None: nowhere).
        callbacks: :class:`Callback` s run at the end of iterations (more: :meth:`add_callback`).
    """

    def __init__(
        self,
        env: TrackingEnv,
        cfg: TrainCfg,
        run_dir: str | os.PathLike | None,
        callbacks: list[Callback] | None = None,
    ):
        self.train_cfg = cfg
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.callbacks: list[Callback] = list(callbacks or [])
        train_cfg = rsl_rl_config(cfg)
        train_cfg["algorithm"]["class_name"] = StubbornPPO
        super().__init__(env, train_cfg, log_dir=None, device=cfg.runner.device)
        self.env: TrackingEnv
        self.alg: StubbornPPO
        self.alg.update_threads = cfg.runner.torch_threads or torch.get_num_threads()
        self.logger = RunLogger(self)
        self.iteration_times: dict[str, float] = {}
        """Seconds of the last iteration: collect (env + policy), env (env.step only), update."""
        self._deadline = float("inf")
        self._next_save = float("inf")  # time.monotonic() of the next checkpoint by time

    def _configure_multi_gpu(self) -> None:
        distributed.configure_runner(self)  # the process group is made by distributed.init

    def add_callback(
        self, every: int, fn: Callable[[StubbornRunner, int, MLPModel], dict | None]
    ) -> None:
        """Run ``fn`` after every ``every``-th completed iteration (see :class:`Callback`)."""
        if every < 1:
            raise ValueError(f"callback interval must be at least 1 iteration, got {every}")
        self.callbacks.append(Callback(every, fn))

    # ------------------------------------------------------------------------------- training
    def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
        """rsl-rl's ``learn()`` for ``num_learning_iterations`` more iterations, fewer if
        ``runner.max_minutes`` runs out; then a checkpoint (Ctrl-C: a checkpoint, and return).
        Episodes already start at AdpS-sampled frames: ``init_at_random_ep_len`` stays off."""
        self.logger.open(self.run_dir)
        budget = self.train_cfg.runner.max_minutes
        self._deadline = time.monotonic() + 60.0 * budget if budget > 0 else float("inf")
        self._schedule_save()
        self._set_curriculum(self.current_learning_iteration)
        if not self.env.perturbed:  # the first episodes (begun when the env was made) too
            self.env.reset(torch.arange(self.env.num_envs, device=self.env.device))
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # collection; StubbornPPO.update takes its own
        try:
            super().learn(num_learning_iterations, init_at_random_ep_len=False)
        except _BudgetSpent:
            log.info(
                "time budget of %g min spent after %d iterations",
                budget,
                self.current_learning_iteration,
            )
        except KeyboardInterrupt:
            path = self._save_numbered()
            if path is not None:
                log.info(
                    "interrupted: saved %s (%d iterations)", path, self.current_learning_iteration
                )
            return
        except OSError as exc:
            raise self.logger.failed(exc) from None
        finally:
            torch.set_num_threads(threads)
            self.logger.close()
        self._save_numbered()

    def end_iteration(self, done: int) -> None:
        """After ``done`` completed iterations: checkpoint, callbacks, warm-up, time budget."""
        if done % self.cfg["save_interval"] == 0 or time.monotonic() >= self._next_save:
            self._save_numbered()
        due = [cb for cb in self.callbacks if done % cb.every == 0]
        if due:
            policy = self.policy_copy()
            for cb in due:
                scalars = cb.fn(self, done, policy) or {}
                self.logger.scalars(scalars, done)
                if scalars and not self.logger.disable_logs:
                    log.info("  ".join(f"{k.split('/')[-1]} {v:.2f}" for k, v in scalars.items()))
        self._set_curriculum(done)
        if distributed.agree(time.monotonic() >= self._deadline):  # all ranks stop together
            raise _BudgetSpent

    def _set_curriculum(self, iteration: int) -> None:
        """The rules in force from a (0-based) iteration on: the hard-termination and the
        perturbation warm-ups."""
        env_cfg = self.train_cfg.env
        self.env.termination = termination_at(env_cfg.termination, iteration)
        self.env.perturbed = iteration >= env_cfg.perturbation_warmup_iterations

    def policy_copy(self) -> MLPModel:
        """A copy of the current actor in eval mode, on the runner's device (training's own stays
        as it is: eval mode would freeze its observation normalizer)."""
        state = {
            "config": to_dict(self.train_cfg),
            "obs_layout": self.env.obs_layout,
            "joint_names": list(self.env.robot.joint_names),
            "actor_state_dict": self.alg.get_policy().state_dict(),
        }
        return ckpt.inference_policy(state, self.device)

    def _save_numbered(self) -> Path | None:
        if self.run_dir is None or self.gpu_global_rank != 0:
            return None
        path = self.run_dir / f"model_{self.current_learning_iteration}.pt"
        self.save(path)
        self._schedule_save()
        r = self.train_cfg.runner
        ckpt.prune_checkpoints(self.run_dir, r.keep_last, r.keep_every)
        return path

    def _schedule_save(self) -> None:
        minutes = self.train_cfg.runner.save_minutes
        self._next_save = time.monotonic() + 60.0 * minutes if minutes > 0 else float("inf")

    # ---------------------------------------------------------------------------- checkpoints
    def checkpoint_dict(self) -> dict:
        env = self.env
        state = self.alg.save()
        state.update(
            {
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
                "rng": ckpt.rng_state(env.gen),
            }
        )
        return state

    def save(self, path: str | os.PathLike, infos: dict | None = None) -> None:
        """Write a Stubborn checkpoint atomically (:func:`.checkpoint.save_checkpoint`)."""
        state = self.checkpoint_dict()
        state["infos"] = infos
        ckpt.save_checkpoint(state, path)

    def load(
        self,
        path: str | os.PathLike,
        load_cfg: dict | None = None,
        strict: bool = True,
        map_location: str | None = None,
    ) -> dict:
        """Restore networks, optimizer, iteration count, AdpS weights and random streams from a
        checkpoint written on any device; the envs start fresh episodes (as in rsl-rl)."""
        state = ckpt.load_checkpoint(path, map_location=map_location or self.device)
        ckpt.check_compatible(state, self.env, path, cfg=self.train_cfg)
        self.alg.load(state, load_cfg, strict)
        self.current_learning_iteration = int(state["iter"])
        self.env.sampler.load_state_dict(state["sampler"])
        self.env.num_diverged = int(state["num_diverged"])
        ckpt.restore_rng(state, self.env.gen)
        return state
