"""Terrain after training: `stubborn eval` / `play` and sim2sim (ONNX alone plus the library) put
each clip's support boxes in the physics as training did, so a robot whose reference stands on a
box is judged standing on it; the video draws the boxes."""

from __future__ import annotations

import json

import onnx
import pytest
import torch
import yaml
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.trainer.config import TrainCfg
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.eval.sim2sim import PolicyMetadata, Sim2Sim
from stubborn.trainer.evaluate import evaluate_checkpoint
from stubborn.trainer.rl.export import export_onnx
from stubborn.trainer.rl.runner import StubbornRunner
from tests.fixtures.libraries import ROBOT, write_library
from tests.fixtures.training import small_video_args, tiny_train_args

TOP = 0.3  # m
UNDER = {"lo": [-0.6, -0.6], "hi": [0.6, 0.6], "top": TOP}


@pytest.fixture(scope="module")
def policy(tmp_path_factory):
    """An untrained residual policy (a zero action plays the reference back through the PD
    loop) on a library with a flat clip and one whose robot stands on a box: checkpoint, ONNX,
    library."""
    d = tmp_path_factory.mktemp("terrain_eval")
    lib = write_library(
        d / "lib.h5",
        [("flat", 60, 0.0), ("box", 60, 0.0)],
        boxes={"box": [UNDER]},
        heights={"box": ROBOT.default_root_height + TOP},
    )
    cfg = TrainCfg(motions=lib)
    cfg.env.num_envs = 2
    cfg.env.action_offset = "reference"
    cfg.policy.actor_hidden_dims = [32, 32]
    cfg.policy.critic_hidden_dims = [32, 32]
    torch.manual_seed(0)
    runner = StubbornRunner(TrackingEnv(cfg.env, lib), cfg, None)
    for p in runner.alg.get_policy().parameters():  # a policy that outputs zero: the reference
        p.data.zero_()
    ckpt = d / "model_0.pt"
    runner.save(ckpt)
    onnx_path = d / "policy.onnx"
    export_onnx(ckpt, onnx_path)
    return ckpt, onnx_path, lib


def test_eval_and_sim2sim_stand_on_the_box(policy):
    ckpt, onnx_path, lib = policy
    report = evaluate_checkpoint(ckpt, lib, num_envs=2, backend="cpu")
    by_clip = {c.clip: c for c in report.clips}
    assert by_clip["box"].success and by_clip["flat"].success
    # the box clip is tracked as well as the flat one: the box holds the robot TOP m up
    assert abs(by_clip["box"].mpbpe_mm - by_clip["flat"].mpbpe_mm) < 10.0
    (placed,) = report.terrain["box"]  # the stored footprint (box_margin 0)
    assert placed["lo"] == pytest.approx([-0.6, -0.6]) and placed["top"] == pytest.approx(TOP)
    assert report.terrain["flat"] == []

    meta = {p.key: p.value for p in onnx.load(str(onnx_path)).metadata_props}
    assert meta["terrain"] == "library" and float(meta["terrain_box_margin"]) == 0.0
    sim = Sim2Sim(onnx_path)
    library = sim.open_library(lib)
    box, _ = sim.run_clip(library, "box")
    flat, _ = sim.run_clip(library, "flat")  # the box is parked again for a flat clip
    assert box.success and flat.success
    assert abs(box.mpbpe_mm - flat.mpbpe_mm) < 10.0


def test_sim2sim_of_a_flat_floor_policy_drops_the_robot(policy, monkeypatch):
    """A policy exported without terrain (or before it existed) gets no boxes in sim2sim: the box
    clip's robot falls TOP m, beyond the success rule's 0.25 m."""
    _, onnx_path, lib = policy
    real = PolicyMetadata.from_onnx

    def flat(path):
        meta = real(path)
        return type(meta)(**{**meta.__dict__, "terrain": "off"})

    monkeypatch.setattr(PolicyMetadata, "from_onnx", classmethod(lambda cls, p: flat(p)))
    sim = Sim2Sim(onnx_path)
    box, _ = sim.run_clip(sim.open_library(lib), "box")
    assert not box.success


def test_play_renders_the_box(policy, tmp_path):
    ckpt, _, lib = policy
    video = tmp_path / "box.gif"
    result = CliRunner().invoke(
        app, ["play", str(ckpt), "--motions", lib, *small_video_args("box", video)]
    )
    assert result.exit_code == 0, result.output
    assert video.stat().st_size > 0


def test_train_on_a_box_library_records_the_resolved_terrain(policy, tmp_path):
    _, _, lib = policy
    run = tmp_path / "run"
    result = CliRunner().invoke(app, tiny_train_args(lib, run))
    assert result.exit_code == 0, result.output
    text = (run / "config.yaml").read_text()
    assert "env.terrain.enabled=true, env.terrain.pool_size=1" in text
    assert yaml.safe_load(text)["env"]["terrain"]["enabled"] is None  # the setting itself: auto
    assert (run / "model_2.pt").is_file()


def test_cli_eval_judges_with_or_without_the_boxes(policy):
    """`stubborn eval --flat-floor` takes the box away from the terrain-trained policy: the robot
    that stood on it now falls TOP m short and fails the success rule."""
    ckpt, _, lib = policy
    cli = CliRunner()
    success = {}
    for flag in ("--terrain", "--flat-floor"):
        args = f"--motions {lib} --clip box --num-envs 1 --json {flag}".split()
        result = cli.invoke(app, ["eval", str(ckpt), *args])
        assert result.exit_code == 0, result.output
        (clip,) = json.loads(result.stdout)["clips"]
        success[flag] = clip["success"]
    assert success == {"--terrain": True, "--flat-floor": False}
