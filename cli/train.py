"""`stubborn train`: one PPO policy that tracks every clip of a motion library and recovers from falls."""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import typer

from .common import (
    BACKEND_HELP,
    NO_VERIFY,
    check_backend,
    console,
    err_console,
    require_library,
    signal_name,
    stop_exit,
    stopped_by,
    user_errors,
)


@user_errors
def train(
    motions: Path | None = typer.Option(
        None,
        "--motions",
        help="Motion library (.h5) at 50 Hz; on --resume, default the checkpoint's",
    ),
    num_envs: int | None = typer.Option(None, "--num-envs", help="Parallel envs (default 4096)"),
    max_iterations: int | None = typer.Option(
        None,
        "--max-iterations",
        help="Train until this many PPO iterations are done in total, "
        "counting those of a resumed checkpoint (default 30000)",
    ),
    run_dir: Path | None = typer.Option(
        None,
        "--run-dir",
        help="Output folder: config.yaml, "
        "checkpoints, TensorBoard logs (default runs/stubborn, or the "
        "resumed checkpoint's folder)",
    ),
    resume: Path | None = typer.Option(
        None,
        "--resume",
        help="Continue from this checkpoint, or from a run folder's newest checkpoint that "
        "loads: its configuration, networks, optimizer, iteration and AdpS weights; "
        "options given here override its configuration",
    ),
    init_from: Path | None = typer.Option(
        None,
        "--init-from",
        help="Start a new run from this checkpoint's networks and optimizer, on any library "
        "(a curriculum: one clip first, then all); iterations and AdpS weights start at 0",
    ),
    no_pt: bool = typer.Option(
        False,
        "--no-pt",
        help="Hard termination instead of probabilistic (the paper's w/o PT ablation)",
    ),
    hard_warmup: int | None = typer.Option(
        None,
        "--hard-warmup",
        help="Hard termination for the first N iterations, PT after (not in the paper; default 0)",
    ),
    no_adaptive_sampling: bool = typer.Option(
        False, "--no-adaptive-sampling", help="Uniform start frames (the paper's w/o AdpS ablation)"
    ),
    no_domain_rand: bool = typer.Option(
        False, "--no-domain-rand", help="Nominal physics, no action delay"
    ),
    no_push: bool = typer.Option(False, "--no-push", help="No random pushes"),
    seed: int | None = typer.Option(None, "--seed", help="Random seed (default 1)"),
    device: str | None = typer.Option(
        None,
        "--device",
        help="cpu, cuda or cuda:K: policy, "
        "env tensors and, with the warp backend, physics "
        "(default cpu)",
    ),
    backend: str | None = typer.Option(
        None, "--backend", help=f"{BACKEND_HELP} (default: the run's, else auto)"
    ),
    threads: int | None = typer.Option(
        None,
        "--threads",
        help="Physics threads of the cpu backend (default: the cores this process may use)",
    ),
    max_minutes: float | None = typer.Option(
        None,
        "--max-minutes",
        help="Stop (with a checkpoint) after this many minutes of this invocation",
    ),
    save_interval: int | None = typer.Option(
        None, "--save-interval", help="Iterations between checkpoints (default 500)"
    ),
    save_minutes: float | None = typer.Option(
        None,
        "--save-minutes",
        help="Minutes between checkpoints as well (default 10; 0: by iterations only)",
    ),
    no_verify: bool = NO_VERIFY,
    actor_anchor_pos: bool = typer.Option(
        False,
        "--actor-anchor-pos",
        help="The actor also reads the anchor position relative to the "
        "reference, with the world root height (BeyondMimic's layout; needs a state estimator)",
    ),
    preset: str | None = typer.Option(
        None,
        "--preset",
        help="Start from a named configuration: paper (the default: the paper's values, for GPUs) "
        "or cpu (what learns fastest on a few CPU cores; trainer/config.py says how it differs); "
        "the options below apply on top",
    ),
    overrides: list[str] | None = typer.Option(
        None,
        "--set",
        help="Any configuration field, e.g. "
        "--set env.termination.p_term=0.01 (repeatable; see config.yaml)",
    ),
) -> None:
    """Train a tracking policy with probabilistic termination and adaptive sampling (rsl-rl PPO).

    Ctrl-C, SIGTERM and SIGHUP save a checkpoint and stop (a second one stops at once)."""
    from ..trainer.config import TrainCfg, apply_overrides, apply_preset, override_value
    from ..trainer.physics import resolve_backend
    from ..trainer.rl.checkpoint import latest_checkpoint
    from ..trainer.train import config_from_checkpoint
    from ..trainer.train import train as run_training

    if resume is None and motions is None:
        raise ValueError("--motions LIB.h5 is required (unless --resume gives a checkpoint)")
    if resume is not None and init_from is not None:
        raise ValueError("--resume and --init-from exclude each other")
    if init_from is not None and not init_from.is_file():
        raise ValueError(f"--init-from {init_from}: no such checkpoint file")
    if resume is not None and resume.is_dir():
        resume, skipped = latest_checkpoint(resume)
        for line in skipped:
            err_console.print(f"warning: {line}", highlight=False, soft_wrap=True)
        console.print(f"resuming from {resume}", highlight=False)
    cfg = config_from_checkpoint(resume) if resume is not None else TrainCfg()
    if preset is not None:
        cfg = apply_preset(cfg, preset)
    if resume is not None and run_dir is None:
        cfg.run_dir = str(resume.parent)
    if device not in (None, "cpu") and not device.startswith("cuda"):
        raise ValueError(f"--device must be cpu or cuda, got {device!r}")
    check_backend(backend)
    if device is not None and device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ValueError("--device cuda: no CUDA device is available on this machine")
    given = {
        "motions": None if motions is None else str(motions),
        "run_dir": None if run_dir is None else str(run_dir),
        "init_from": None if init_from is None else str(init_from),
        "env.num_envs": num_envs,
        "env.nthread": threads,
        "env.backend": backend,
        "runner.max_iterations": max_iterations,
        "runner.seed": seed,
        "runner.device": device,
        "runner.save_interval": save_interval,
        "runner.save_minutes": save_minutes,
        "runner.max_minutes": max_minutes,
        "env.termination.probabilistic": False if no_pt else None,
        "env.termination.hard_warmup_iterations": hard_warmup,
        "env.sampling.enabled": False if no_adaptive_sampling else None,
        "env.domain_rand.enabled": False if no_domain_rand else None,
        "env.push.enabled": False if no_push else None,
        "env.observations.anchor_pos.actor": True if actor_anchor_pos else None,
        "env.verify_library": False if no_verify else None,
    }
    sets = [f"{k}={override_value(v)}" for k, v in given.items() if v is not None]
    cfg = apply_overrides(cfg, sets + list(overrides or []))
    require_library(cfg.motions)
    term = cfg.env.termination
    pt = (
        "off (hard termination)"
        if not term.probabilistic
        else (
            f"on after {term.hard_warmup_iterations} iterations of hard termination"
            if term.hard_warmup_iterations
            else "on"
        )
    )
    physics = resolve_backend(cfg.env.backend, cfg.runner.device)
    console.print(
        f"training on {cfg.motions}: preset {cfg.preset}, {cfg.env.num_envs} envs ({physics} physics), "
        f"PT {pt}, AdpS "
        f"{'on' if cfg.env.sampling.enabled else 'off'}, outputs in {cfg.run_dir}"
    )
    with _progress_on_console():
        run_training(cfg, resume=resume)
    if stopped_by() is not None:  # the checkpoint is saved: say so and exit as the signal asks
        err_console.print(
            f"stopped ({signal_name()}): resume with --resume {cfg.run_dir}", highlight=False
        )
        raise typer.Exit(stop_exit())


class _ConsoleHandler(logging.Handler):
    def emit(self, record: logging.LogRecord) -> None:
        console.print(self.format(record), highlight=False, soft_wrap=True)


@contextlib.contextmanager
def _progress_on_console():
    """The trainer reports through :mod:`logging`; show its INFO lines on the console."""
    logger = logging.getLogger("stubborn.trainer")
    handler, level = _ConsoleHandler(), logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
