"""Training (what ``stubborn train`` calls): :func:`train` builds the env, the run directory, the
recovery probe (``recovery_probe.interval``, a :class:`~stubborn.trainer.rl.runner.Callback`) and
the runner (:mod:`stubborn.trainer.rl.runner`), resumes if asked, and runs PPO.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch

from ..motionlib.files import atomic_write_text
from .env import TrackingEnv
from .eval.probe import RecoveryProbe
from .rl import checkpoint as ckpt
from .rl import distributed
from .rl.config import TrainCfg, dump_yaml
from .rl.runner import Callback, StubbornRunner

log = logging.getLogger(__name__)


def train(
    cfg: TrainCfg, resume: str | os.PathLike | None = None, callbacks: list[Callback] | None = None
) -> StubbornRunner:
    """Train (or resume) until ``cfg.runner.max_iterations`` iterations are completed."""
    cfg.validate()
    if cfg.runner.torch_threads > 0:
        torch.set_num_threads(cfg.runner.torch_threads)
    # torchrun: one process per device, own envs and seed; rank 0 alone writes (rl/distributed.py).
    rank = distributed.current_rank()
    cfg.runner.device = distributed.rank_device(cfg.runner.device, rank)
    distributed.init(cfg.runner.device, rank)
    seed = cfg.runner.seed + rank.rank
    torch.manual_seed(seed)
    env = TrackingEnv(cfg.env, cfg.motions, device=cfg.runner.device, seed=seed)
    run_dir = Path(cfg.run_dir) if rank.is_main else None
    if run_dir is not None:
        run_dir.mkdir(parents=True, exist_ok=True)
        # what "auto" settings became for this library, as a comment YAML readers skip
        t = env.terrain
        resolved = (
            f"# resolved for {cfg.motions}: env.terrain.enabled={str(t.enabled).lower()}, "
            f"env.terrain.pool_size={t.pool_size}\n"
        )
        atomic_write_text(run_dir / "config.yaml", dump_yaml(cfg) + resolved)
    callbacks = list(callbacks or [])
    if cfg.recovery_probe.interval > 0:
        probe = RecoveryProbe(cfg.recovery_probe, cfg.env, cfg.motions, device=cfg.runner.device)
        callbacks.append(
            Callback(cfg.recovery_probe.interval, lambda runner, it, policy: probe(policy))
        )
    runner = StubbornRunner(env, cfg, run_dir, callbacks)
    if resume is not None:
        runner.load(resume)
        log.info("resumed %s at iteration %d", resume, runner.current_learning_iteration)
    elif cfg.init_from:
        warm_start(runner, cfg.init_from)
        log.info("networks and optimizer from %s", cfg.init_from)
    distributed.sync_start(runner, seed, rank)
    remaining = cfg.runner.max_iterations - runner.current_learning_iteration
    if remaining > 0:
        runner.learn(remaining)
    return runner


def warm_start(runner: StubbornRunner, path: str | os.PathLike) -> None:
    """Load another run's networks and optimizer into ``runner`` (``TrainCfg.init_from``).

    Unlike a resume the library may differ (the AdpS weights, per library frame, are not
    taken) and the iteration count stays 0, so iteration-based schedules such as
    ``env.termination.hard_warmup_iterations`` count from this run's start."""
    state = ckpt.load_checkpoint(path, map_location=runner.device)
    ckpt.check_compatible(state, runner.env, path, same_library=False, cfg=runner.train_cfg)
    runner.alg.load(state, {"actor": True, "critic": True, "optimizer": True}, strict=True)


def config_from_checkpoint(path: str | os.PathLike) -> TrainCfg:
    """The resolved configuration a checkpoint was trained with."""
    return ckpt.checkpoint_config(ckpt.load_checkpoint(path))
