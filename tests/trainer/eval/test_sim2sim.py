"""`stubborn sim2sim`: an exported policy run in plain MuJoCo from its ONNX metadata alone agrees
with `stubborn eval` of the checkpoint it came from; the CLI; refusals."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import onnx
import pytest
import torch
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.trainer.config import TrainCfg
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.eval.sim2sim import Sim2Sim
from stubborn.trainer.evaluate import evaluate_checkpoint
from stubborn.trainer.rl.export import export_onnx
from stubborn.trainer.rl.runner import StubbornRunner
from tests.fixtures.libraries import write_library
from tests.fixtures.training import small_video_args


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return write_library(
        tmp_path_factory.mktemp("s2slib") / "lib.h5", [("walk", 40, 0.4), ("sway", 30, 0.0)]
    )


@pytest.fixture(scope="module")
def exports(lib, tmp_path_factory):
    """(actor_anchor_pos, action_offset) -> (checkpoint, ONNX), made once per module."""
    made = {}

    def get(actor_anchor_pos: bool, action_offset: str = "default"):
        key = (actor_anchor_pos, action_offset)
        if key not in made:
            made[key] = exported(lib, tmp_path_factory.mktemp("export"), *key)
        return made[key]

    return get


def exported(lib, folder, actor_anchor_pos: bool, action_offset: str = "default"):
    """An untrained tiny policy with non-trivial normalizer statistics: checkpoint and ONNX."""
    cfg = TrainCfg(motions=lib)
    cfg.env.num_envs = 2
    cfg.env.observations.anchor_pos.actor = actor_anchor_pos
    cfg.env.action_offset = action_offset
    cfg.policy.actor_hidden_dims = [32, 32]
    cfg.policy.critic_hidden_dims = [32, 32]
    torch.manual_seed(0)
    runner = StubbornRunner(TrackingEnv(cfg.env, lib), cfg, None)
    norm = runner.alg.get_policy().obs_normalizer
    gen = torch.Generator().manual_seed(0)
    norm._mean.copy_(0.05 * torch.randn(norm._mean.shape, generator=gen))
    norm._std.copy_(0.8 + 0.4 * torch.rand(norm._std.shape, generator=gen))
    ckpt = folder / "model_0.pt"
    runner.save(ckpt)
    policy = folder / "policy.onnx"
    export_onnx(ckpt, policy)
    return ckpt, policy


@pytest.mark.parametrize(
    "actor_anchor_pos, action_offset", [(False, "default"), (True, "default"), (False, "reference")]
)
def test_sim2sim_agrees_with_eval_of_the_checkpoint(
    lib, exports, tmp_path, actor_anchor_pos, action_offset
):
    ckpt, policy = exports(actor_anchor_pos, action_offset)
    report = evaluate_checkpoint(ckpt, lib, num_envs=2)
    alone = tmp_path / "policy.onnx"  # sim2sim reads the ONNX file only: nothing else beside it
    shutil.copy(policy, alone)
    sim = Sim2Sim(alone)
    assert sim.meta.action_offset == action_offset
    assert sim.meta.observation_layout == ("privileged" if actor_anchor_pos else "proprioceptive")
    assert sim.obs_dim == (160 if actor_anchor_pos else 157)
    library = sim.open_library(lib)
    for expected in report.clips:
        got, _ = sim.run_clip(library, expected.clip)
        assert got.frames == expected.frames and got.scored_frames == expected.scored_frames
        assert got.success == expected.success and not got.diverged
        # Same protocol and physics; onnxruntime vs torch and mj_step vs the batched backend
        # (cold-started solver per control step) leave small differences.
        assert got.mpbpe_mm == pytest.approx(expected.mpbpe_mm, rel=0.03)
        for key in ("mpjpe_mrad", "mpjve_mrad_s", "delta_acc_rad_s2", "max_root_height_error_m"):
            assert getattr(got, key) == pytest.approx(getattr(expected, key), rel=0.01), key
        assert expected.mpbpe_mm > 10.0  # an untrained policy: the numbers compared are not zeros


def test_cli_sim2sim_prints_json_renders_and_refuses_bad_input(lib, exports, tmp_path):
    _, policy = exports(False)
    cli = CliRunner()
    video = tmp_path / "walk.mp4"
    # A process of its own: rendering here, in the test process, made test_support's colour
    # check of a later render fail when the whole suite runs (cause not found).
    args = ["sim2sim", str(policy), "--motions", lib, *small_video_args("walk", video), "--json"]
    run = subprocess.run(
        [sys.executable, "-m", "stubborn.cli.main", *args], capture_output=True, text=True
    )
    assert run.returncode == 0, run.stdout + run.stderr
    data = json.loads(run.stdout[: run.stdout.rindex("}") + 1])
    assert [c["clip"] for c in data["clips"]] == ["walk"]
    assert data["observation_layout"] == "proprioceptive"
    assert data["clips"][0]["scored_frames"] == 39 and video.stat().st_size > 0
    result = cli.invoke(app, ["sim2sim", str(policy), "--motions", lib])
    assert result.exit_code == 0, result.output
    assert "MPBPE" in result.output and "sway" in result.output

    bare = onnx.load(policy)
    del bare.metadata_props[:]
    onnx.save(bare, tmp_path / "bare.onnx")
    for args, message in [
        (["sim2sim", str(tmp_path / "bare.onnx"), "--motions", lib], "metadata lacks"),
        (["sim2sim", str(tmp_path / "missing.onnx"), "--motions", lib], "no such ONNX policy"),
        (
            ["sim2sim", str(policy), "--motions", lib, "--clip", "moonwalk"],
            "no clip named 'moonwalk'",
        ),
        (["sim2sim", str(policy), "--motions", lib, "-o", str(tmp_path / "a.avi")], ".mp4 or .gif"),
    ]:
        result = cli.invoke(app, args)
        assert result.exit_code == 2, result.output
        assert message in result.output, result.output
