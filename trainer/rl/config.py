"""Typed configuration of a training run (:class:`TrainCfg`: the env's, PPO's, the runner's and
the recovery probe's sections); defaults are the paper's values (and BeyondMimic's where
the paper follows it without giving numbers).

A run is described by one :class:`TrainCfg`; :func:`to_dict` / :func:`from_dict` round-trip it
through plain data (the ``config.yaml`` a run writes next to its outputs and the copy stored in
every checkpoint), and :func:`apply_overrides` sets any field from ``section.field=value`` strings
(the CLI's ``--set``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from dataclasses import dataclass, field

import torch
import yaml

from ..env.config import ACTION_OFFSETS, EnvCfg
from ..eval.recovery import RecoveryProbeCfg
from ..physics.choose import BACKENDS


@dataclass
class PolicyCfg:
    """Actor and critic MLPs (BeyondMimic's sizes), rsl-rl ``MLPModel``."""

    actor_hidden_dims: list[int] = field(default_factory=lambda: [512, 256, 128])
    critic_hidden_dims: list[int] = field(default_factory=lambda: [512, 256, 128])
    activation: str = "elu"
    init_std: float = 1.0
    obs_normalization: bool = True


@dataclass
class PPOCfg:
    """rsl-rl PPO arguments (BeyondMimic's values)."""

    learning_rate: float = 1.0e-3
    schedule: str = "adaptive"
    desired_kl: float = 0.01
    gamma: float = 0.99
    lam: float = 0.95
    clip_param: float = 0.2
    entropy_coef: float = 0.005
    value_loss_coef: float = 1.0
    use_clipped_value_loss: bool = True
    max_grad_norm: float = 1.0
    num_learning_epochs: int = 5
    num_mini_batches: int = 4
    use_mixed_precision: bool = False
    """rsl-rl's bfloat16 autocast of the update's forward pass and losses (float32 weights,
    gradients and optimizer state; rollouts stay float32). Not in BeyondMimic's recipe; CPUs with
    AMX or AVX512-BF16 and recent GPUs run those products several times faster."""


@dataclass
class RunnerCfg:
    num_steps_per_env: int = 24
    max_iterations: int = 30000
    save_interval: int = 500
    """Iterations between checkpoints (one is also written at the end, on Ctrl-C and SIGTERM)."""
    save_minutes: float = 10.0
    """Wall-clock minutes between checkpoints as well (a run killed by SIGKILL or a power cut loses
    at most this much); 0 = by iterations only."""
    keep_last: int = 5
    """Numbered checkpoints kept: the newest ``keep_last`` ..."""
    keep_every: int = 1000
    """... and every one at a multiple of ``keep_every`` iterations (0: no more); the rest are
    deleted as new ones are written, so a long run does not fill the disk."""
    max_minutes: float = 0.0
    """Wall-clock budget of one invocation (checkpoint and stop when spent); 0 = none."""
    seed: int = 1
    device: str = "cpu"
    torch_threads: int = 0
    """torch intra-op threads for the PPO update (collection always uses 1); 0 keeps torch's default."""


@dataclass
class TrainCfg:
    preset: str = "paper"
    """The named preset (:data:`PRESETS`) the run started from; recorded with the run."""
    motions: str = ""
    """Motion library (.h5)."""
    run_dir: str = "runs/stubborn"
    init_from: str = ""
    """Checkpoint whose networks (actor, critic, their observation normalizers, the exploration
    std) and optimizer state a fresh run starts from, on any library of the same robot and
    observation layout: a curriculum (one clip first, then the whole library). The iteration
    count, AdpS weights and random streams start fresh. Empty: new networks. Ignored on resume."""
    env: EnvCfg = field(default_factory=EnvCfg)
    policy: PolicyCfg = field(default_factory=PolicyCfg)
    algorithm: PPOCfg = field(default_factory=PPOCfg)
    runner: RunnerCfg = field(default_factory=RunnerCfg)
    recovery_probe: RecoveryProbeCfg = field(default_factory=RecoveryProbeCfg)

    def validate(self) -> None:
        """Raise ValueError for settings that cannot work together."""
        env = self.env
        if env.num_envs < 1 or env.episode_length < 1:
            raise ValueError("env.num_envs and env.episode_length must be positive")
        if env.sampling.t_max != env.episode_length:
            raise ValueError(
                f"env.sampling.t_max ({env.sampling.t_max}) must equal env.episode_length "
                f"({env.episode_length}): T_max is the same in paper Eqs. (5)-(6)"
            )
        if self.runner.num_steps_per_env * env.num_envs < self.algorithm.num_mini_batches:
            raise ValueError("fewer samples per iteration than PPO mini-batches")
        r = self.runner
        if r.save_interval < 1 or r.save_minutes < 0 or r.keep_last < 1 or r.keep_every < 0:
            raise ValueError(
                "runner.save_interval and runner.keep_last must be >= 1, runner.save_minutes "
                f"and runner.keep_every >= 0 (got {r.save_interval}, {r.keep_last}, "
                f"{r.save_minutes}, {r.keep_every})"
            )
        for name in (
            "friction",
            "action_delay_s",
            "kp_kd_scale",
            "armature_scale",
            "link_mass_scale",
            "base_mass_add",
            "base_com_add",
        ):
            lo, hi = getattr(env.domain_rand, name)
            if not lo <= hi:
                raise ValueError(f"env.domain_rand.{name}: low {lo} > high {hi}")
        if env.backend not in BACKENDS:
            raise ValueError(
                f"env.backend must be one of {', '.join(BACKENDS)}, got {env.backend!r}"
            )
        if env.nthread < 0 or env.nconmax < 1 or env.njmax < 1:
            raise ValueError("env.nthread must be >= 0, env.nconmax and env.njmax >= 1")
        if env.termination.hard_warmup_iterations < 0 or env.perturbation_warmup_iterations < 0:
            raise ValueError(
                "env.termination.hard_warmup_iterations and env.perturbation_warmup_iterations "
                "must be >= 0"
            )
        if env.action_offset not in ACTION_OFFSETS:
            raise ValueError(
                f"env.action_offset must be one of {', '.join(ACTION_OFFSETS)}, "
                f"got {env.action_offset!r}"
            )
        if env.rewards.joint_error not in ("mean", "sum"):
            raise ValueError(
                f"env.rewards.joint_error must be 'mean' or 'sum', got {env.rewards.joint_error!r}"
            )
        if env.termination.orientation_error not in ("tilt", "full"):
            raise ValueError(
                "env.termination.orientation_error must be 'tilt' or 'full', "
                f"got {env.termination.orientation_error!r}"
            )
        obs = env.observations
        terms = [f.name for f in dataclasses.fields(obs) if "func" in f.metadata]
        if not any(getattr(obs, name).actor for name in terms):
            raise ValueError("env.observations: no term is in the actor group")
        if (
            env.termination.p_term < 0
            or env.termination.p_term > 1
            or not math.isfinite(env.termination.p_term)
        ):
            raise ValueError("env.termination.p_term must lie in [0, 1]")


def cpu_has_fast_bf16() -> bool:
    """Whether this CPU multiplies bfloat16 matrices in hardware (AMX-BF16 or AVX512-BF16)."""
    caps = torch.cpu.get_capabilities()
    return bool(caps.get("amx_bf16") or caps.get("avx512_bf16"))


# Named starting points for `stubborn train --preset NAME`: overrides of the paper's defaults, each
# with why. Command-line options and --set apply on top.
PRESETS: dict[str, dict[str, object]] = {
    # The paper's values (the defaults): for GPU runs with thousands of envs.
    "paper": {},
    # What learns fastest per minute of a 2-core CPU (benchmarks/train_real.py; figures in the
    # README). Deviations from the paper, and why:
    "cpu": {
        # A few hundred envs is what 2 cores step at a useful rate (paper: 4096 on a GPU).
        "env.num_envs": 256,
        # Residual actions around the reference (see EnvCfg.action_offset): on a CPU budget of
        # ~1e7 steps a default-pose policy is still learning to stand when the time runs out.
        "env.action_offset": "reference",
        # Exploration noise sized for residual actions: std 1 is +-0.25 effort/kp rad on every
        # joint target (0.55 rad at the hips) around a motion the policy already follows; with
        # 0.4, hard-terminated episodes after 30 iterations last 45 steps instead of 33 (measured
        # here on the benchmarks/train_real.py segments).
        "policy.init_std": 0.4,
        # Hard termination first, then PT (the paper uses PT from the start): an untrained policy
        # falls at once, and with PT ~60% of a CPU run's samples are then spent lying down. 2,500
        # iterations is about a 90-minute CPU run: on benchmarks/train_real.py's real segments, PT
        # after 250 hard iterations left the policy lying down for the rest of a 60-minute run
        # (e_kp 0.13 -> 0.36 m), so on a CPU budget the whole run tracks first; PT then starts on
        # a run continued from it (the README's ablation).
        "env.termination.hard_warmup_iterations": 2500,
        # rsl-rl's bfloat16 autocast in the update only where the CPU multiplies bfloat16 in
        # hardware (AMX or AVX512-BF16): there it halves the update (3.6-4.2 -> 1.7-2.1 s per
        # iteration at 256 envs); on an AVX2-only CPU (an AMD EPYC here) the emulated products
        # make the update 13x slower (1.8 -> 24.4 s). Resolved when the preset is applied and
        # recorded as true/false in the run's config.yaml.
        "algorithm.use_mixed_precision": cpu_has_fast_bf16,
        # runner.torch_threads is not set: the update runs on torch's default threads (one per
        # core). On an idle 2-core machine two threads take 0.98 s per update at 256 envs, one
        # 1.81 s; where other jobs share the cores two threads can collapse (18.4 s vs 2.7 s
        # measured once): then --set runner.torch_threads=1.
    },
}


def apply_preset(cfg: TrainCfg, name: str) -> TrainCfg:
    """``cfg`` with preset ``name``'s overrides applied (and recorded in ``cfg.preset``)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    values = {"preset": name, **PRESETS[name]}
    values = {k: v() if callable(v) else v for k, v in values.items()}
    return apply_overrides(cfg, [f"{k}={override_value(v)}" for k, v in values.items()])


def override_value(value) -> str:
    """``value`` written as the right-hand side of a ``section.field=value`` override (JSON, which
    YAML reads back as the same bool, number, string or list)."""
    return json.dumps(value)


def to_dict(cfg) -> dict:
    """Plain nested dict (tuples become lists) for yaml/json and checkpoints."""
    return dataclasses.asdict(cfg, dict_factory=lambda items: {k: _plain(v) for k, v in items})


def _plain(value):
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value


def from_dict(cls: type, data: dict):
    """Inverse of :func:`to_dict`; unknown keys are an error, missing keys keep their defaults."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    names = {f.name for f in dataclasses.fields(cls)}
    for key, value in data.items():
        if key not in names:
            raise ValueError(f"unknown configuration key {cls.__name__}.{key}")
        kwargs[key] = _coerce(hints[key], value, f"{cls.__name__}.{key}")
    return cls(**kwargs)


def _coerce(tp, value, where: str):
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a mapping")
        return from_dict(tp, value)
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise ValueError(f"{where}: expected {len(args)} values, got {value!r}")
        return tuple(_coerce(a, v, where) for a, v in zip(args, value))
    if origin is list:
        (arg,) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        return [_coerce(arg, v, where) for v in value]
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) != 1 or len(typing.get_args(tp)) != 2:
            raise TypeError(f"{where}: only X | None unions are supported in configs")
        return None if value is None else _coerce(args[0], value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        return str(value)
    raise TypeError(f"{where}: unsupported config type {tp}")


def apply_overrides(cfg: TrainCfg, overrides: list[str]) -> TrainCfg:
    """Return a copy of ``cfg`` with ``dotted.path=value`` overrides applied (values parsed as YAML,
    e.g. ``env.domain_rand.enabled=false``, ``env.push.interval_s=[2, 4]``)."""
    data = to_dict(cfg)
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form section.field=value")
        path, raw = item.split("=", 1)
        keys = path.strip().split(".")
        node = data
        for k in keys[:-1]:
            if not isinstance(node, dict) or k not in node:
                raise ValueError(f"override {item!r}: no configuration section {k!r}")
            node = node[k]
        if not isinstance(node, dict) or keys[-1] not in node or isinstance(node[keys[-1]], dict):
            raise ValueError(f"override {item!r}: no configuration field {path!r}")
        node[keys[-1]] = yaml.safe_load(raw)
    return from_dict(TrainCfg, data)


def dump_yaml(cfg: TrainCfg) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def rsl_rl_config(cfg: TrainCfg) -> dict:
    """The ``train_cfg`` dict rsl-rl 5.5.1's ``OnPolicyRunner`` reads."""
    p = cfg.policy
    model = {
        "class_name": "MLPModel",
        "activation": p.activation,
        "obs_normalization": p.obs_normalization,
    }
    return {
        "num_steps_per_env": cfg.runner.num_steps_per_env,
        "save_interval": cfg.runner.save_interval,
        "obs_groups": {"actor": ["actor"], "critic": ["critic"]},
        "actor": {
            **model,
            "hidden_dims": list(p.actor_hidden_dims),
            "distribution_cfg": {
                "class_name": "GaussianDistribution",
                "init_std": p.init_std,
                "std_type": "scalar",
            },
        },
        "critic": {**model, "hidden_dims": list(p.critic_hidden_dims)},
        "algorithm": {"class_name": "PPO", **to_dict(cfg.algorithm)},
        "check_for_nan": True,
    }
