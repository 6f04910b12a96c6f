"""What an action means: the default pose or the reference as its zero (``env.action_offset``),
and the ``cpu`` preset that uses the latter."""

from __future__ import annotations

import pytest
import torch

from stubborn.trainer.config import PRESETS, TrainCfg, apply_preset
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.rl.config import dump_yaml
from tests.fixtures.libraries import write_library


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return write_library(tmp_path_factory.mktemp("act") / "lib.h5", [("walk", 60, 0.4)])


def _targets(env: TrackingEnv, actions: torch.Tensor) -> torch.Tensor:
    """The joint targets (N, substeps, J) the env hands the physics for one step."""
    seen = []
    step = env.backend.step
    env.backend.step = lambda targets: (seen.append(targets.clone()), step(targets))
    env.step(actions)
    env.backend.step = step
    return seen[0]


@pytest.mark.parametrize("offset", ["default", "reference"])
def test_a_zero_action_targets_the_default_pose_or_the_next_reference_frame(lib, offset):
    cfg = TrainCfg(motions=lib).env
    cfg.num_envs, cfg.action_offset = 3, offset
    cfg.domain_rand.enabled = False  # no action delay: every substep gets the new target
    env = TrackingEnv(cfg, lib, seed=1)
    frame = env.frame.clone()
    targets = _targets(env, torch.zeros(3, env.num_actions))
    expect = (
        env.reference(frame + 1).tracking.joint_pos
        if offset == "reference"
        else env.default_joint_pos.expand(3, -1)
    )
    torch.testing.assert_close(targets, expect.unsqueeze(1).expand_as(targets))
    # and an action moves the target by action_scale per unit, either way
    frame = env.frame.clone()
    ones = _targets(env, torch.ones(3, env.num_actions))
    base = env.action_base(frame + 1)
    torch.testing.assert_close(ones[:, -1], (base + env.action_scale).expand(3, -1))


def test_presets_apply_their_overrides_and_are_recorded():
    cfg = apply_preset(TrainCfg(), "cpu")
    assert cfg.preset == "cpu" and cfg.env.action_offset == "reference"
    assert cfg.env.num_envs == PRESETS["cpu"]["env.num_envs"]
    assert apply_preset(TrainCfg(), "paper") == TrainCfg()  # the defaults are the paper's
    with pytest.raises(ValueError, match="unknown preset 'gpu'; choose from paper, cpu"):
        apply_preset(TrainCfg(), "gpu")
    bad = TrainCfg()
    bad.env.action_offset = "zero"
    with pytest.raises(ValueError, match="env.action_offset must be one of default, reference"):
        bad.validate()


@pytest.mark.parametrize("bf16", [False, True])
def test_the_cpu_preset_uses_bfloat16_only_where_the_cpu_has_it(monkeypatch, bf16):
    # the hardware is read when the preset is applied; the run records the resolved true/false
    caps = {"avx2": True, "amx_bf16": bf16, "avx512_bf16": False}
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: caps)
    cfg = apply_preset(TrainCfg(), "cpu")
    assert cfg.algorithm.use_mixed_precision is bf16
    assert f"use_mixed_precision: {str(bf16).lower()}" in dump_yaml(cfg)
