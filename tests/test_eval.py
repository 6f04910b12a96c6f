"""Evaluation, export and playback: metric definitions on kinematic replays with known errors, the
recovery rule, that the metrics tell a standing robot from a perfect tracker, seeded pushes, ONNX
parity with the torch policy, the CLI, and refusals of bad input."""

from __future__ import annotations

import json
import math

import h5py
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from tensordict import TensorDict
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.trainer.backend import MujocoCpuBackend
from stubborn.trainer.config import TrainCfg
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.checkpoint import inference_policy, load_checkpoint, read_checkpoint
from stubborn.trainer.evaluate import Evaluator, PushTest, ghost_qpos
from stubborn.trainer.torch_math import quat_from_yaw, quat_mul, quat_rotate, quat_rotate_inverse
from stubborn.trainer.train import StubbornRunner

from test_env import ROBOT, write_library

CLIPS = [("walk", 60, 0.4), ("sway", 40, 0.0), ("short", 12, 0.2)]


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    return write_library(tmp_path_factory.mktemp("evallib") / "lib.h5", CLIPS)


@pytest.fixture(scope="module")
def ckpt(lib, tmp_path_factory):
    """An untrained runner's checkpoint whose actor normalizer has non-trivial statistics (so that
    export has something to fold)."""
    cfg = TrainCfg(motions=lib)
    cfg.env.num_envs = 2
    cfg.policy.actor_hidden_dims = [32, 32]
    cfg.policy.critic_hidden_dims = [32, 32]
    runner = StubbornRunner(TrackingEnv(cfg.env, lib), cfg, None)
    norm = runner.alg.get_policy().obs_normalizer
    gen = torch.Generator().manual_seed(0)
    norm._mean.copy_(0.5 * torch.randn(norm._mean.shape, generator=gen))
    norm._std.copy_(0.2 + 2 * torch.rand(norm._std.shape, generator=gen))
    path = tmp_path_factory.mktemp("ckpt") / "model_0.pt"
    runner.save(path)
    return path


class ReplayBackend(MujocoCpuBackend):
    """Physics replaced by kinematic replay: each step puts the robot into the reference state of
    the frame the env moves to, with known errors added: joint position/velocity offsets, the whole
    robot turned by ``yaw`` about the world z axis and shifted by ``shift`` (drift, which MPBPE must
    ignore), and a root pitch of ``pitch`` rad on the steps ``pitch_steps`` (a, b) after each clip
    start (a tracking loss of known duration)."""

    def __init__(self, num_envs, dq=0.0, dqd=0.0, yaw=0.0, shift=(0.0, 0.0, 0.0), pitch=0.0, pitch_steps=(0, -1)):
        super().__init__(ROBOT, num_envs, ROBOT.tracked_bodies, nthread=1)
        self.env: TrackingEnv | None = None
        self.dq, self.dqd, self.yaw, self.shift = dq, dqd, yaw, torch.tensor(shift)
        self.pitch, self.pitch_steps = pitch, pitch_steps

    def step(self, joint_targets):
        env, n = self.env, self.num_envs
        frame = env.frame + 1  # the env advances its frame after stepping the physics
        ref = env.reference(frame)
        k = frame - env.start_frame
        lost = (k >= self.pitch_steps[0]) & (k <= self.pitch_steps[1])
        half = 0.5 * self.pitch * lost.float()
        tilt = torch.stack([torch.cos(half), 0 * half, torch.sin(half), 0 * half], dim=1)  # about body y
        turn = quat_from_yaw(torch.full((n,), self.yaw))
        quat = quat_mul(turn, quat_mul(ref.root_quat, tilt))
        qpos = torch.cat([quat_rotate(turn, ref.root_pos) + self.shift, quat, ref.tracking.joint_pos + self.dq], 1)
        ang_b = quat_rotate_inverse(quat, quat_rotate(turn, ref.root_ang_vel))
        qvel = torch.cat([quat_rotate(turn, ref.root_lin_vel), ang_b, ref.tracking.joint_vel + self.dqd], 1)
        self.set_state(torch.arange(n), qpos, qvel)


def replay_evaluator(lib, n=3, **errors) -> Evaluator:
    backend = ReplayBackend(n, **errors)
    ev = Evaluator(TrainCfg().env, lib, n, backend=backend)
    backend.env = ev.env
    return ev


def zero_policy(obs):
    """Holds the default pose: zero actions are the default joint positions as PD targets."""
    return torch.zeros(obs["actor"].shape[0], ROBOT.num_joints)


def by_clip(results):
    return {r.clip: r for r in results}


# ---------------------------------------------------------------------------------- metrics


def test_replay_of_the_reference_scores_zero_and_drift_is_ignored(lib):
    """The reference itself as the robot, turned by 2 rad and shifted by metres: every error is
    ~0 (frames aligned, yaw-aligned root-relative positions), every clip a success."""
    ev = replay_evaluator(lib, yaw=2.0, shift=(3.0, -2.0, 0.0))
    results, _, env_steps, _ = ev.run(zero_policy)
    assert [r.clip for r in results] == ["walk", "sway", "short"]
    for r, (_, T, _) in zip(results, CLIPS):
        assert r.frames == T and r.scored_frames == T - 1 and r.success and not r.diverged
        assert r.mpbpe_mm < 0.05 and r.mpjpe_mrad < 1e-3 and r.mpjve_mrad_s < 1e-3 and r.delta_acc_rad_s2 < 1e-3
        assert r.max_root_height_error_m < 1e-5
    assert env_steps == 3 * (60 - 1)  # one batch, as long as its longest clip


def test_known_errors_give_the_defined_numbers(lib):
    """Constant offsets of 0.1 rad on every joint and 0.5 rad/s on every joint velocity, and the
    robot 0.3 m lower: MPJPE 100, MPJVE 500, Delta-acc only from the first step's velocity jump
    (0.5 rad/s / 0.02 s, averaged over T - 1 steps), MPBPE 0 (positions are root-relative) and a
    failure on the 0.25 m height bound."""
    results = replay_evaluator(lib, dq=0.1, dqd=0.5, shift=(0.0, 0.0, -0.3)).run(zero_policy)[0]
    for r, (_, T, _) in zip(results, CLIPS):
        assert r.mpjpe_mrad == pytest.approx(100.0, abs=1e-3)
        assert r.mpjve_mrad_s == pytest.approx(500.0, abs=1e-3)
        assert r.delta_acc_rad_s2 == pytest.approx(0.5 / 0.02 / (T - 1), rel=1e-4)
        assert r.max_root_height_error_m == pytest.approx(0.3, abs=1e-5)
        assert not r.success
    # MPBPE depends on body positions only: joint offsets move bodies, a height shift does not.
    shifted = by_clip(replay_evaluator(lib, shift=(0.0, 0.0, -0.3)).run(zero_policy)[0])
    assert all(r.mpbpe_mm < 0.05 for r in shifted.values())


def test_recovery_rule_counts_the_steps_until_tracking_holds(lib):
    """A tracking loss (root pitched 1.5 rad, e_pos far above both thresholds) on steps 6..6+m-1
    after the clip start, i.e. the m steps right after a push at k = 5: r = m for both thresholds;
    recovered iff m <= W - H (W = 20, H = 5 steps). The 12-frame clip is too short to take part."""
    push = PushTest(0.0, time_s=0.1, window_s=0.4, hold_s=0.1)
    for m, recovered in [(8, True), (15, True), (16, False)]:
        ev = replay_evaluator(lib, pitch=1.5, pitch_steps=(6, 5 + m))
        results = by_clip(ev.run(zero_policy, push=push)[0])
        for name in ("walk", "sway"):
            r = results[name]
            assert r.push_peak_error_m > 0.25
            assert r.recovery_steps == ({"0.15": m, "0.25": m} if recovered else {"0.15": None, "0.25": None})
        assert results["short"].recovery_steps is None and results["short"].push_peak_error_m is None


def test_metrics_discriminate_standing_still_from_tracking(lib):
    """A policy that only holds the default pose, in real physics, scores far worse than the
    kinematic replay of the reference (the upper bound)."""
    replay = by_clip(replay_evaluator(lib).run(zero_policy)[0])
    standing = by_clip(Evaluator(TrainCfg().env, lib, 3).run(zero_policy)[0])
    for name in ("walk", "sway"):
        s, r = standing[name], replay[name]
        assert s.mpbpe_mm > 20.0 and s.mpbpe_mm > 100 * max(r.mpbpe_mm, 0.01)
        assert s.mpjpe_mrad > 30.0 and s.mpjpe_mrad > 100 * max(r.mpjpe_mrad, 0.01)
        assert s.mpjve_mrad_s > 100.0 and s.delta_acc_rad_s2 > 1.0
    assert standing["walk"].mpbpe_mm > standing["short"].mpbpe_mm  # errors grow over a longer clip


def test_pushes_are_seeded_and_batching_does_not_change_results(lib):
    push = PushTest(5.0, time_s=0.2, window_s=0.4, hold_s=0.1, trials=2, seed=7)
    a = Evaluator(TrainCfg().env, lib, 6).run(zero_policy, push=push)[0]
    b = Evaluator(TrainCfg().env, lib, 2).run(zero_policy, push=push)[0]  # 3 batches, other order
    assert a == b
    directions = [r.push_direction_deg for r in a]
    assert len(set(directions)) == 6 and all(0 <= d < 360 for d in directions)
    other = Evaluator(TrainCfg().env, lib, 6).run(zero_policy, push=PushTest(5.0, time_s=0.2, window_s=0.4,
                                                                               hold_s=0.1, trials=2, seed=8))[0]
    assert [r.push_direction_deg for r in other] != directions
    # A 5 m/s kick knocks the standing robot well off the reference.
    assert all(r.push_peak_error_m > 0.1 for r in a if r.recovery_steps is not None)


def test_ghost_is_the_reference_moved_to_the_robots_pelvis_and_heading():
    """A robot that is the reference turned and shifted in the world has the ghost on top of it."""
    gen = torch.Generator().manual_seed(2)
    T = 5
    ref = torch.cat([torch.randn(T, 3, generator=gen), torch.nn.functional.normalize(torch.randn(T, 4, generator=gen)),
                     torch.randn(T, 29, generator=gen)], 1)
    turn = quat_from_yaw(torch.full((T,), 1.3))
    shift = torch.tensor([2.0, -1.0, 0.0])
    robot = torch.cat([quat_rotate(turn, ref[:, :3]) + shift, quat_mul(turn, ref[:, 3:7]), ref[:, 7:]], 1)
    ghost = ghost_qpos(robot, ref)
    torch.testing.assert_close(ghost[:, :3], robot[:, :3])
    torch.testing.assert_close(ghost[:, 7:], robot[:, 7:])
    torch.testing.assert_close((ghost[:, 3:7] * robot[:, 3:7]).sum(-1).abs(), torch.ones(T))  # same rotation
    beside = ghost_qpos(robot, ref, lateral_offset=0.8)
    torch.testing.assert_close((beside[:, :3] - ghost[:, :3]).norm(dim=-1), torch.full((T,), 0.8))


# ------------------------------------------------------------------------------------ export


def test_export_cli_writes_onnx_matching_the_torch_policy(ckpt, tmp_path):
    out = tmp_path / "policy.onnx"
    result = CliRunner().invoke(app, ["export", str(ckpt), "-o", str(out)])
    assert result.exit_code == 0, result.output
    model = onnx.load(out)
    # Normalizer folded into the first layer: a plain MLP on raw observations.
    assert {node.op_type for node in model.graph.node} <= {"Gemm", "Elu"}
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["joint_names"].split(",") == list(ROBOT.joint_names)
    for key, values in [("joint_stiffness", ROBOT.kp), ("joint_damping", ROBOT.kd),
                        ("default_joint_pos", ROBOT.default_joint_pos), ("action_scale", ROBOT.action_scale)]:
        np.testing.assert_allclose([float(v) for v in meta[key].split(",")], values, rtol=1e-5)
    state = read_checkpoint(ckpt)
    assert meta["observation_names"].split(",") == [name for name, _ in state["obs_layout"]["actor"]]
    assert meta["anchor_body_name"] == "torso_link"
    assert meta["body_names"].split(",") == list(ROBOT.tracked_bodies)

    policy = inference_policy(state)
    session = ort.InferenceSession(str(out))
    gen = torch.Generator().manual_seed(1)
    for batch in (1, 16):
        obs = 2.0 * torch.randn(batch, sum(map(int, meta["observation_dims"].split(","))), generator=gen)
        with torch.inference_mode():
            expected = policy(TensorDict({"actor": obs}, batch_size=[batch])).numpy()
        got = session.run(["actions"], {"obs": obs.numpy()})[0]
        np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())


# --------------------------------------------------------------------------------------- CLI


def test_cli_eval_writes_json_and_csv_and_play_renders(ckpt, lib, tmp_path):
    cli = CliRunner()
    report = tmp_path / "report.json"
    table = tmp_path / "clips.csv"
    result = cli.invoke(app, ["eval", str(ckpt), "--motions", lib, "--json", str(report), "--csv", str(table),
                              "--push", "5", "--push-time", "0.2", "--push-window", "0.4", "--push-hold", "0.1"])
    assert result.exit_code == 0, result.output
    assert "MPBPE" in result.output and "recovery after a 5 m/s push" in result.output
    data = json.loads(report.read_text())
    assert [c["clip"] for c in data["clips"]] == ["walk", "sway", "short"]
    assert data["overall"]["clips"] == 3 and 0.0 <= data["overall"]["success_rate"] <= 1.0
    assert data["overall"]["push_trials"] == 2  # "short" cannot hold a 0.4 s window after 0.2 s
    rows = table.read_text().splitlines()
    assert rows[0].startswith("clip,trial,frames,") and "recovery_steps_0.15" in rows[0] and len(rows) == 4
    assert math.isclose(float(rows[1].split(",")[4]), data["clips"][0]["mpbpe_mm"])

    result = cli.invoke(app, ["eval", str(ckpt), "--motions", lib, "--clip", "short", "--json", "-"])
    assert result.exit_code == 0, result.output
    assert [c["clip"] for c in json.loads(result.output)["clips"]] == ["short"]

    video = tmp_path / "short.mp4"
    result = cli.invoke(app, ["play", str(ckpt), "--motions", lib, "--clip", "short", "-o", str(video),
                              "--width", "160", "--height", "120"])
    assert result.exit_code == 0, result.output
    assert video.stat().st_size > 0 and "short" in result.output and "MPBPE" in result.output


def test_cli_refuses_bad_input(ckpt, lib, tmp_path):
    cli = CliRunner()

    def refused(args, message):
        result = cli.invoke(app, args)
        assert result.exit_code == 2, result.output
        assert message in result.output, result.output

    junk = tmp_path / "junk.pt"
    junk.write_text("not a checkpoint")
    for command in (["eval", str(junk), "--motions", lib], ["export", str(junk)]):
        refused(command, "not a Stubborn checkpoint")
    refused(["eval", str(tmp_path / "missing.pt"), "--motions", lib], "no such checkpoint")

    state = load_checkpoint(ckpt)
    other_robot = tmp_path / "other_robot.pt"
    torch.save({**state, "robot_fingerprint": "0123456789abcdef"}, other_robot)
    refused(["eval", str(other_robot), "--motions", lib], "trained for robot 0123456789abcdef")
    refused(["export", str(other_robot)], "trained for robot 0123456789abcdef")
    other_obs = tmp_path / "other_obs.pt"
    actor = [("command", 58), ("anchor_pos", 3), ("base_lin_vel", 3)]
    torch.save({**state, "obs_layout": {**state["obs_layout"], "actor": actor}}, other_obs)
    refused(["eval", str(other_obs), "--motions", lib], "observations command(58), anchor_pos(3), base_lin_vel(3)")

    foreign = write_library(tmp_path / "foreign.h5", [("walk", 20, 0.4)])
    with h5py.File(foreign, "r+") as h:  # a library retargeted for another robot
        h.attrs["robot_fingerprint"] = "fedcba9876543210"
    refused(["eval", str(ckpt), "--motions", foreign], "was written for robot fedcba9876543210")
    refused(["eval", str(ckpt), "--motions", lib, "--clip", "moonwalk"], "no clip named 'moonwalk'")
    refused(["play", str(ckpt), "--motions", lib, "--clip", "moonwalk", "-o", str(tmp_path / "a.mp4")],
            "no clip named 'moonwalk'")
    refused(["play", str(ckpt), "--motions", lib, "--clip", "walk", "-o", str(tmp_path / "a.avi")], ".mp4 or .gif")
    refused(["eval", str(ckpt), "--motions", lib, "--push", "5", "--push-hold", "9"], "hold < window")
