"""The configuration of a training run in one place: every section's dataclass and the helpers
that read, override and write it. Each is defined next to what it configures (the env's in
:mod:`.env.config` and the terms' modules, the run's in :mod:`.rl.config`, the recovery probe's in
:mod:`.eval.recovery`); this module gathers them for users and the CLI.
"""

from .env.config import ACTION_OFFSETS, DomainRandCfg, EnvCfg, PushCfg, ResetCfg
from .env.observations import ObservationsCfg
from .env.rewards import RewardCfg
from .env.sampling import AdaptiveSamplingCfg
from .env.termination import TerminationCfg
from .eval.recovery import RecoveryProbeCfg
from .rl.config import (
    PRESETS,
    PolicyCfg,
    PPOCfg,
    RunnerCfg,
    TrainCfg,
    apply_overrides,
    apply_preset,
    dump_yaml,
    from_dict,
    override_value,
    rsl_rl_config,
    to_dict,
)

__all__ = [
    "ACTION_OFFSETS",
    "PRESETS",
    "AdaptiveSamplingCfg",
    "DomainRandCfg",
    "EnvCfg",
    "ObservationsCfg",
    "PPOCfg",
    "PolicyCfg",
    "PushCfg",
    "RecoveryProbeCfg",
    "ResetCfg",
    "RewardCfg",
    "RunnerCfg",
    "TerminationCfg",
    "TrainCfg",
    "apply_overrides",
    "apply_preset",
    "dump_yaml",
    "from_dict",
    "override_value",
    "rsl_rl_config",
    "to_dict",
]
