"""`stubborn train` end to end on a tiny library: iterations, checkpoints, resume, Ctrl-C, config,
the time budget, iteration callbacks, and checkpoints that move between devices."""

from __future__ import annotations

import pytest
import torch
import yaml
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.trainer.config import TrainCfg, apply_overrides, from_dict, to_dict
from stubborn.trainer.rl.checkpoint import CheckpointMismatch, load_checkpoint
from stubborn.trainer.rl.runner import StubbornRunner
from stubborn.trainer.train import train
from tests.fixtures.libraries import write_library
from tests.fixtures.training import tiny_cfg, tiny_train_args


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    d = tmp_path_factory.mktemp("trainlib")
    return write_library(d / "tiny.h5", [("walk", 30, 0.4), ("sway", 20, 0.0)])


def test_cli_trains_two_iterations_then_resumes(lib, tmp_path):
    run = tmp_path / "run"
    cli = CliRunner()
    args = [*tiny_train_args(lib, run), "--no-pt"]
    result = cli.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "it 2/2" in result.output
    written = yaml.safe_load((run / "config.yaml").read_text())
    assert (
        written["env"]["num_envs"] == 4 and written["env"]["termination"]["probabilistic"] is False
    )
    first = load_checkpoint(run / "model_2.pt")
    assert first["iter"] == 2
    assert first["obs_layout"]["actor"][0] == ("command", 58)
    assert "anchor_pos" not in dict(first["obs_layout"]["actor"])  # proprioceptive by default
    assert "anchor_pos" in dict(first["obs_layout"]["critic"])
    weights = first["sampler"]["weights"]
    assert (
        float(weights.min()) < 1.0
    )  # 24 steps on 20-30 frame clips: episodes ended and updated AdpS
    assert list(run.glob("events.out.tfevents.*"))

    result = cli.invoke(
        app, ["train", "--resume", str(run / "model_2.pt"), "--max-iterations", "4"]
    )
    assert result.exit_code == 0, result.output
    assert "resumed" in result.output and "it 3/4" in result.output and "it 2/" not in result.output
    second = load_checkpoint(run / "model_4.pt")
    assert second["iter"] == 4
    assert (
        second["config"]["env"]["termination"]["probabilistic"] is False
    )  # the checkpoint's config
    # Adam's step count continued from the first run's (2 iterations x 5 epochs x 4 mini-batches)
    steps = [s["step"] for s in second["optimizer_state_dict"]["state"].values()]
    assert float(steps[0]) == 4 * 5 * 4


def test_resume_restores_sampler_weights_and_refuses_other_library(lib, tmp_path):
    cfg = tiny_cfg(lib, tmp_path / "a", max_iterations=1)
    runner = train(cfg)
    # every optimizer step's learning rate of the update is kept (5 epochs x 4 mini-batches)
    lrs = runner.alg.learning_rates
    assert len(lrs) == 5 * 4 and all(1e-5 <= lr <= 1e-2 for lr in lrs)
    assert lrs[-1] == runner.alg.learning_rate
    saved = load_checkpoint(tmp_path / "a" / "model_1.pt")
    torch.testing.assert_close(saved["sampler"]["weights"], runner.env.sampler.weights)

    fresh = StubbornRunner(type(runner.env)(cfg.env, lib, seed=5), cfg, tmp_path / "b")
    assert float(fresh.env.sampler.weights.min()) == 1.0
    fresh.load(tmp_path / "a" / "model_1.pt")
    torch.testing.assert_close(fresh.env.sampler.weights, saved["sampler"]["weights"])
    assert fresh.current_learning_iteration == 1

    other = write_library(tmp_path / "other.h5", [("walk", 31, 0.4)])
    stranger = StubbornRunner(type(runner.env)(cfg.env, other, seed=5), cfg, tmp_path / "c")
    with pytest.raises(CheckpointMismatch, match="AdpS weights"):
        stranger.load(tmp_path / "a" / "model_1.pt")


def test_init_from_starts_a_new_run_on_another_library(lib, tmp_path):
    """A curriculum: networks and optimizer from a run on one library, iterations and AdpS fresh."""
    cli = CliRunner()
    first = tmp_path / "first"
    assert cli.invoke(app, [*tiny_train_args(lib, first), "--no-pt"]).exit_code == 0
    source = load_checkpoint(first / "model_2.pt")
    other = write_library(tmp_path / "other.h5", [("walk", 31, 0.4), ("turn", 25, 0.3)])
    second = tmp_path / "second"
    args = [*tiny_train_args(other, second), "--max-iterations", "1"]  # the last one counts
    result = cli.invoke(app, [*args, "--no-pt", "--init-from", str(first / "model_2.pt")])
    assert result.exit_code == 0, result.output
    assert "it 1/1" in result.output
    assert yaml.safe_load((second / "config.yaml").read_text())["init_from"] == str(
        first / "model_2.pt"
    )
    after = load_checkpoint(second / "model_1.pt")
    assert after["iter"] == 1 and after["library_id"] != source["library_id"]
    # Adam continued (2 iterations before, one here; 5 epochs x 4 mini-batches each)
    steps = [s["step"] for s in after["optimizer_state_dict"]["state"].values()]
    assert float(steps[0]) == 3 * 5 * 4
    # the normalizer's running statistics continued too
    key = next(k for k in source["actor_state_dict"] if k.endswith("count"))
    assert after["actor_state_dict"][key] > source["actor_state_dict"][key]

    both = [*args, "--init-from", str(first / "model_2.pt"), "--resume", str(first)]
    result = cli.invoke(app, both)
    assert result.exit_code != 0 and "exclude each other" in result.output
    result = cli.invoke(app, [*args, "--init-from", str(tmp_path / "none.pt")])
    assert result.exit_code != 0 and "no such checkpoint" in result.output


def test_hard_warmup_switches_to_pt_after_its_iterations(lib, tmp_path, monkeypatch):
    cfg = tiny_cfg(lib, tmp_path, max_iterations=3, save_interval=100)
    cfg.env.termination.hard_warmup_iterations = 2
    from stubborn.trainer import env as env_module

    rules = []
    real_step = env_module.TrackingEnv.step

    def recording(self, actions):
        rules.append(self.termination.probabilistic)
        return real_step(self, actions)

    monkeypatch.setattr(env_module.TrackingEnv, "step", recording)
    train(cfg)
    assert rules == [False] * 24 + [True] * 12  # 12 steps per iteration
    assert (
        load_checkpoint(tmp_path / "model_3.pt")["config"]["env"]["termination"][
            "hard_warmup_iterations"
        ]
        == 2
    )


def test_perturbation_warmup_turns_perturbations_on_after_its_iterations(
    lib, tmp_path, monkeypatch
):
    cfg = tiny_cfg(lib, tmp_path, max_iterations=3, save_interval=100)
    cfg.env.perturbation_warmup_iterations = 2
    from stubborn.trainer import env as env_module

    perturbed = []
    real_step = env_module.TrackingEnv.step

    def recording(self, actions):
        perturbed.append(self.perturbed)
        return real_step(self, actions)

    monkeypatch.setattr(env_module.TrackingEnv, "step", recording)
    train(cfg)
    assert perturbed == [False] * 24 + [True] * 12  # 12 steps per iteration


def test_ctrl_c_saves_a_checkpoint_and_returns(lib, tmp_path, monkeypatch):
    cfg = tiny_cfg(lib, tmp_path, max_iterations=5, save_interval=100)
    from stubborn.trainer import env as env_module

    calls = {"n": 0}
    real_step = env_module.TrackingEnv.step

    def interrupted(self, actions):
        calls["n"] += 1
        if calls["n"] == 12 + 5:  # in the second iteration's rollout
            raise KeyboardInterrupt
        return real_step(self, actions)

    monkeypatch.setattr(env_module.TrackingEnv, "step", interrupted)
    runner = train(cfg)
    assert runner.current_learning_iteration == 1
    assert load_checkpoint(tmp_path / "model_1.pt")["iter"] == 1
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporary files


def test_config_overrides_round_trip():
    cfg = apply_overrides(
        TrainCfg(),
        [
            "env.domain_rand.friction=[0.5, 0.9]",
            "env.termination.p_term=0.01",
            "runner.device=cuda",
            "env.push.enabled=false",
        ],
    )
    assert cfg.env.domain_rand.friction == (0.5, 0.9) and cfg.env.termination.p_term == 0.01
    assert cfg.runner.device == "cuda" and cfg.env.push.enabled is False
    assert from_dict(TrainCfg, yaml.safe_load(yaml.safe_dump(to_dict(cfg)))) == cfg
    with pytest.raises(ValueError, match="no configuration field"):
        apply_overrides(TrainCfg(), ["env.nope=1"])
    with pytest.raises(ValueError, match="expected true/false"):
        apply_overrides(TrainCfg(), ["env.push.enabled=3"])
    with pytest.raises(ValueError, match="joint_error"):
        apply_overrides(TrainCfg(), ["env.rewards.joint_error=max"]).validate()


def test_cli_refuses_bad_input(lib, tmp_path):
    cli = CliRunner()
    result = cli.invoke(app, ["train", "--num-envs", "4"])
    assert result.exit_code == 2 and "--motions" in result.output
    slow = write_library(tmp_path / "slow.h5", [("walk", 30, 0.4)])
    import h5py

    with h5py.File(slow, "r+") as h:  # pretend it was written at 30 Hz
        h.attrs["fps"] = 30.0
    result = cli.invoke(
        app, ["train", "--motions", slow, "--num-envs", "4", "--run-dir", str(tmp_path / "r")]
    )
    assert result.exit_code == 2 and "30.0 Hz" in result.output
    result = cli.invoke(
        app, ["train", "--motions", lib, "--set", "env.nope=1", "--run-dir", str(tmp_path / "r")]
    )
    assert result.exit_code == 2 and "env.nope" in result.output


def test_callbacks_run_every_k_iterations_and_log_their_scalars(lib, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = tiny_cfg(lib, tmp_path, max_iterations=4, save_interval=100)
    calls = []

    def probe(runner, iteration, policy):
        calls.append((iteration, policy.training, runner.alg.get_policy().training))
        obs = runner.env.get_observations()
        with torch.inference_mode():
            actions = policy(obs)
        return {"probe/mean_abs_action": float(actions.abs().mean()), "probe/iteration": iteration}

    env = type_env()(cfg.env, lib, seed=1)
    runner = StubbornRunner(env, cfg, tmp_path)
    runner.add_callback(2, probe)
    runner.learn(4)
    assert [c[0] for c in calls] == [2, 4]
    assert all(not policy_training for _, policy_training, _ in calls)  # a copy in eval mode
    assert runner.alg.get_policy().training  # training's own actor untouched
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    steps = [(e.step, e.value) for e in events.Scalars("probe/iteration")]
    assert steps == [(1, 2.0), (3, 4.0)]  # logged at the iteration (0-based) that completed them
    with pytest.raises(ValueError, match="at least 1"):
        runner.add_callback(0, probe)


def test_time_budget_stops_with_a_checkpoint(lib, tmp_path):
    cfg = tiny_cfg(lib, tmp_path, max_iterations=50, save_interval=100, max_minutes=1e-9)
    runner = train(cfg)
    assert runner.current_learning_iteration == 1
    assert load_checkpoint(tmp_path / "model_1.pt")["iter"] == 1


def _cuda_tagged_save(state, path):
    """torch.save as on a GPU machine: every storage is recorded as living on cuda:0."""
    import torch.serialization as ser

    entry = (-1, lambda storage: "cuda:0", lambda storage, location: None)
    ser._package_registry.insert(0, entry)
    try:
        torch.save(state, path)
    finally:
        ser._package_registry.remove(entry)


def test_checkpoint_from_a_cuda_machine_resumes_on_cpu(lib, tmp_path):
    """Tensors tagged cuda:0 and a CUDA (Philox, 16-byte) env generator state: loads on a CPU-only
    machine, the env's generator is reseeded deterministically from the saved state."""
    cfg = tiny_cfg(lib, tmp_path / "a", max_iterations=1)
    train(cfg)
    state = load_checkpoint(tmp_path / "a" / "model_1.pt")
    state["rng"] = {
        **state["rng"],
        "env": torch.arange(16, dtype=torch.uint8),
        "env_device": "cuda",
        "cuda": [torch.arange(16, dtype=torch.uint8)],
    }
    gpu = tmp_path / "gpu.pt"
    _cuda_tagged_save(state, gpu)
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA"):
            torch.load(gpu, weights_only=False)  # the file really names a CUDA device
    gens = []
    for seed in (5, 6):
        runner = StubbornRunner(type_env()(cfg.env, lib, seed=seed), cfg, None)
        runner.load(gpu)
        assert runner.current_learning_iteration == 1
        assert all(v.device.type == "cpu" for v in runner.alg.get_policy().state_dict().values())
        gens.append(runner.env.gen.get_state())
    torch.testing.assert_close(gens[0], gens[1])  # same reseed whatever the env's own seed
    runner.learn(1)  # and training goes on
    assert runner.current_learning_iteration == 2

    # The same file through `stubborn train --resume` on this machine.
    result = CliRunner().invoke(
        app,
        ["train", "--resume", str(gpu), "--max-iterations", "2", "--run-dir", str(tmp_path / "b")],
    )
    assert result.exit_code == 0, result.output
    assert load_checkpoint(tmp_path / "b" / "model_2.pt")["rng"]["env_device"] == "cpu"


def test_resume_refuses_other_networks(lib, tmp_path):
    cfg = tiny_cfg(lib, tmp_path, max_iterations=1)
    train(cfg)
    other = tiny_cfg(lib, tmp_path, max_iterations=2)
    other.policy.actor_hidden_dims = [16]
    with pytest.raises(CheckpointMismatch, match="networks"):
        train(other, resume=tmp_path / "model_1.pt")


def type_env():
    from stubborn.trainer.env import TrackingEnv

    return TrackingEnv


def test_progress_goes_through_logging_and_the_trainer_never_imports_the_cli(lib, tmp_path, caplog):
    import subprocess
    import sys

    cfg = tiny_cfg(lib, tmp_path, max_iterations=2, save_interval=100)
    with caplog.at_level("INFO", logger="stubborn.trainer"):
        train(cfg)
    lines = [r.getMessage() for r in caplog.records if r.name == "stubborn.trainer.rl.runner"]
    assert [line.split()[1] for line in lines if line.startswith("it ")] == ["1/2", "2/2"]
    code = (
        "import sys, stubborn.trainer.train, stubborn.trainer.eval.sim2sim; "
        "sys.exit(any(m.startswith('stubborn.cli') for m in sys.modules))"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_mixed_precision_reaches_rsl_rl_and_keeps_the_update_close(lib, tmp_path):
    """algorithm.use_mixed_precision is rsl-rl's bfloat16 autocast: from the same start and the
    same rollouts, the first update (20 Adam steps) moves the actor's weights in the direction the
    float32 one does (bfloat16's 3 significant digits leave ~15% apart in norm after 20 steps)."""
    from stubborn.trainer.env import TrackingEnv

    moved = {}
    for mixed in (False, True):
        cfg = tiny_cfg(lib, tmp_path / f"run{mixed}")
        cfg.algorithm.use_mixed_precision = mixed
        torch.manual_seed(0)
        runner = StubbornRunner(TrackingEnv(cfg.env, lib, seed=0), cfg, run_dir=None)
        assert runner.alg.use_mixed_precision is mixed
        before = torch.cat([p.detach().flatten() for p in runner.alg.actor.parameters()])
        runner.learn(1)
        after = torch.cat([p.detach().flatten() for p in runner.alg.actor.parameters()])
        moved[mixed] = after - before
    assert torch.isfinite(moved[True]).all() and moved[False].norm() > 0
    cos = torch.nn.functional.cosine_similarity(moved[True], moved[False], dim=0)
    assert cos > 0.95, f"bf16 update points {float(cos):.3f} (cosine) along the fp32 one"
