"""Evaluation, export and playback: metric definitions on kinematic replays with known errors, the
recovery rules (push: first re-entry after exceeding; fallen start: first step within the
threshold), scaled push schedules, fallen states, seeded and batching-independent trials, the
training probe, that the metrics tell a standing robot from a perfect tracker, ONNX parity with
the torch policy, the CLI, and refusals of bad input."""

from __future__ import annotations

import dataclasses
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
from stubborn.trainer.config import TrainCfg
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.eval.probe import RecoveryProbe
from stubborn.trainer.eval.recovery import (
    FallenTest,
    PushTest,
    RecoveryProbeCfg,
    RecoveryTracker,
    fallen_summary,
    push_summary,
    rate,
)
from stubborn.trainer.eval.rollout import Evaluator
from stubborn.trainer.evaluate import ghost_qpos
from stubborn.trainer.physics import MujocoCpuBackend
from stubborn.trainer.rl.checkpoint import inference_policy, load_checkpoint, read_checkpoint
from stubborn.trainer.rl.runner import StubbornRunner
from stubborn.trainer.torch_math import quat_from_yaw, quat_mul, quat_rotate, quat_rotate_inverse
from stubborn.trainer.train import train
from tests.fixtures.libraries import ROBOT, write_library
from tests.fixtures.training import small_video_args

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

    def __init__(
        self,
        num_envs,
        dq=0.0,
        dqd=0.0,
        yaw=0.0,
        shift=(0.0, 0.0, 0.0),
        pitch=0.0,
        pitch_steps=(0, -1),
        real_steps=0,
    ):
        super().__init__(ROBOT, num_envs, ROBOT.tracked_bodies, nthread=1)
        self.env: TrackingEnv | None = None
        self.dq, self.dqd, self.yaw, self.shift = dq, dqd, yaw, torch.tensor(shift)
        self.pitch, self.pitch_steps = pitch, pitch_steps
        self.real_steps = real_steps
        """The first this many steps are real physics (a fallen start's drop), the rest replay."""

    def step(self, joint_targets):
        if self.real_steps > 0:
            self.real_steps -= 1
            return super().step(joint_targets)
        env, n = self.env, self.num_envs
        frame = env.frame + 1  # the env advances its frame after stepping the physics
        ref = env.reference(frame)
        k = frame - env.start_frame
        lost = (k >= self.pitch_steps[0]) & (k <= self.pitch_steps[1])
        half = 0.5 * self.pitch * lost.float()
        tilt = torch.stack(
            [torch.cos(half), 0 * half, torch.sin(half), 0 * half], dim=1
        )  # about body y
        turn = quat_from_yaw(torch.full((n,), self.yaw))
        quat = quat_mul(turn, quat_mul(ref.root_quat, tilt))
        qpos = torch.cat(
            [quat_rotate(turn, ref.root_pos) + self.shift, quat, ref.tracking.joint_pos + self.dq],
            1,
        )
        ang_b = quat_rotate_inverse(quat, quat_rotate(turn, ref.root_ang_vel))
        qvel = torch.cat(
            [quat_rotate(turn, ref.root_lin_vel), ang_b, ref.tracking.joint_vel + self.dqd], 1
        )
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
        assert (
            r.mpbpe_mm < 0.05
            and r.mpjpe_mrad < 1e-3
            and r.mpjve_mrad_s < 1e-3
            and r.delta_acc_rad_s2 < 1e-3
        )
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


def test_recovery_rule_is_the_first_reentry_after_the_push(lib):
    """A tracking loss (root pitched 1.5 rad, e_pos far above both thresholds) on steps 6..5+m
    after the clip start, i.e. the m steps right after a push at k = 5: exceeded at j = 1,
    recovered at the first step below, j = m + 1, if that lies in the W = 20 step window; without
    a loss the trial never exceeded (reported apart, not as a recovery). The 12-frame clip is too
    short for the window and is skipped by name."""
    push = PushTest(0.0, time_s=0.1, window_s=0.4)
    dt = 0.02
    for m, recovered in [(0, None), (8, True), (19, True), (20, False)]:
        ev = replay_evaluator(lib, pitch=1.5 if m else 0.0, pitch_steps=(6, 5 + m))
        trials, skipped, _, _, _ = ev.run_push(zero_policy, push)
        assert skipped == ["short"] and [t.clip for t in trials] == ["walk", "sway"]
        for t in trials:
            assert t.event_time_s == pytest.approx(0.1) and t.window_s == pytest.approx(0.4)
            assert t.start_error_m < 1e-3 and t.tracking["mpbpe_mm"] >= 0
            if recovered is None:
                assert t.exceeded_s == {"0.15": None, "0.25": None} and t.peak_error_m < 1e-3
                continue
            assert t.peak_error_m > 0.25
            assert t.exceeded_s == {"0.15": pytest.approx(dt), "0.25": pytest.approx(dt)}
            expect = pytest.approx((m + 1) * dt) if recovered else None
            assert t.recovered_s == {"0.15": expect, "0.25": expect}
        s = push_summary(trials, push.thresholds)["0.15"]
        assert s["never_exceeded"]["k"] == (2 if recovered is None else 0)
        assert s["recovered"]["k"] == (2 if recovered else 0)
        assert s["failed"]["k"] == (2 if recovered is False else 0)


def test_recovery_tracker_and_binomial_errors():
    """Exceedance and re-entry per threshold; a dip before any exceedance is no recovery."""
    tracker = RecoveryTracker(2, (0.15, 0.25))
    errors = [[0.10, 0.30], [0.20, 0.20], [0.30, 0.10], [0.12, 0.40], [0.05, 0.05]]
    for j, e in enumerate(errors, start=1):
        tracker.update(torch.tensor(e), torch.full((2,), j), torch.tensor([True, j < 5]))
    assert tracker.exceeded_at.tolist() == [[2, 3], [1, 1]]
    assert tracker.recovered_at.tolist() == [
        [4, 4],
        [3, 2],
    ]  # trial 0 starts below: no recovery at j = 1
    assert tracker.peak.tolist() == pytest.approx(
        [0.30, 0.40]
    ) and tracker.low.tolist() == pytest.approx([0.05, 0.10])
    assert rate(3, 4) == {
        "n": 4,
        "k": 3,
        "rate": 0.75,
        "se": pytest.approx(math.sqrt(0.75 * 0.25 / 4)),
    }
    assert math.isnan(rate(0, 0)["rate"])


def test_push_schedule_scales_to_the_clip():
    """Default: push at min(1 s, 25% of the clip), window min(4 s, rest), at least 1 s of window;
    an explicit time and window are taken as given or the clip is skipped."""
    dt = 0.02
    assert PushTest(5.0).schedule(199, dt) == (49, 149)  # the bundled 4 s sample
    assert PushTest(5.0).schedule(1000, dt) == (50, 200)  # paper's t_rec on a long clip
    assert PushTest(5.0).schedule(60, dt)[1] == -1  # 1.2 s: a 45-step window is under 1 s
    assert PushTest(5.0, time_s=0.5, window_s=3.0).schedule(176, dt) == (25, 150)
    assert PushTest(5.0, time_s=0.5, window_s=3.0).schedule(175, dt)[1] == -1
    assert FallenTest(1).window(199, dt) == 198 and FallenTest(1).window(1000, dt) == 500
    assert FallenTest(1).window(50, dt) == -1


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
    push = PushTest(5.0, time_s=0.2, window_s=0.4, trials=2, seed=7)
    a = Evaluator(TrainCfg().env, lib, 6).run_push(zero_policy, push)[0]
    b = Evaluator(TrainCfg().env, lib, 3).run_push(zero_policy, push)[0]  # 2 batches, other order
    assert a == b and len(a) == 4  # "short" cannot hold a 0.4 s window after 0.2 s
    directions = [r.direction_deg for r in a]
    assert len(set(directions)) == 4 and all(0 <= d < 360 for d in directions)
    other = Evaluator(TrainCfg().env, lib, 6).run_push(
        zero_policy, dataclasses.replace(push, seed=8)
    )[0]
    assert [r.direction_deg for r in other] != directions
    # A 5 m/s kick knocks the standing robot well off the reference.
    assert all(r.peak_error_m > 0.1 for r in a)


FALLEN = FallenTest(3, window_s=0.5, settle_s=0.6, seed=3, min_window_s=0.3)


def test_fallen_starts_lie_on_the_floor_and_are_seeded(lib):
    """Dropped from back, front and side poses and settled: pelvis near the floor, far from the
    reference; the pose-holding policy does not get up; same seed, same trials, whatever the
    batching; another seed, other poses."""
    a, skipped, _, _ = Evaluator(TrainCfg().env, lib, 9).run_fallen(zero_policy, FALLEN)
    assert skipped == ["short"] and [t.clip for t in a] == ["walk"] * 3 + ["sway"] * 3
    for t in a:
        assert t.start_height_m < 0.3 and t.start_error_m > 0.25 and t.exceeded_s == {"0.25": 0.0}
        assert (
            t.kind in ("back", "front", "side")
            and t.recovered_s == {"0.25": None}
            and not t.diverged
        )
        assert t.window_s == pytest.approx(0.5) and t.event_time_s == 0.0
    assert {t.kind for t in a} >= {"back", "front"}
    b = Evaluator(TrainCfg().env, lib, 2).run_fallen(zero_policy, FALLEN)[0]
    assert a == b
    c = Evaluator(TrainCfg().env, lib, 9).run_fallen(
        zero_policy, dataclasses.replace(FALLEN, seed=4)
    )[0]
    assert [t.start_error_m for t in c] != [t.start_error_m for t in a]
    s = fallen_summary(a, 0.25)
    assert (
        s["got_up"] == rate(0, 6)
        and s["not_fallen"]["k"] == 0
        and sum(p["n"] for p in s["by_pose"].values()) == 6
    )


def test_fallen_robot_that_gets_up_is_scored_at_the_first_step_within_the_threshold(lib):
    """Real physics for the drop and settling, then kinematic replay of the reference from step
    k of the window on: the robot 'gets up' at exactly j = k."""
    settle = round(FALLEN.settle_s / 0.02)
    for k in (1, 7):
        backend = ReplayBackend(3, real_steps=settle + k - 1)
        ev = Evaluator(TrainCfg().env, lib, 3, backend=backend)
        backend.env = ev.env
        trials = ev.run_fallen(zero_policy, FALLEN, clip_ids=[0])[0]
        assert [t.recovered_s["0.25"] for t in trials] == [pytest.approx(k * 0.02)] * 3
        assert fallen_summary(trials, 0.25)["time_to_get_up_s"] == pytest.approx(k * 0.02)


def test_recovery_probe_gives_the_same_scalars_and_leaves_training_state_alone(lib):
    cfg = RecoveryProbeCfg(
        interval=1,
        clips=2,
        push_trials=2,
        fallen_trials=1,
        fallen_window_s=0.4,
        min_window_s=0.2,
        push_speed=3.0,
    )
    probe = RecoveryProbe(cfg, TrainCfg().env, lib)
    rng = torch.get_rng_state()
    first = probe(zero_policy)
    assert torch.equal(rng, torch.get_rng_state())
    assert set(first) == {
        f"recovery/push_{k}_{t}" for k in ("recovered", "never_exceeded") for t in ("0.15", "0.25")
    } | {
        "recovery/push_time_to_recover_s_0.15",
        "recovery/push_time_to_recover_s_0.25",
        "recovery/fallen_got_up",
        "recovery/fallen_time_to_get_up_s",
    }
    assert all(0.0 <= first[k] <= 1.0 for k in first if "time" not in k)
    assert probe._clip_ids == [0, 1]  # the 12-frame clip is too short for the window
    second = probe(zero_policy)
    assert first.keys() == second.keys()
    assert all(
        first[k] == second[k] or (math.isnan(first[k]) and math.isnan(second[k])) for k in first
    )
    with pytest.raises(ValueError, match="recovery probe: no clip"):
        RecoveryProbe(dataclasses.replace(cfg, min_window_s=5.0), TrainCfg().env, lib)(zero_policy)


def test_training_logs_the_recovery_probe(lib, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = TrainCfg(motions=lib, run_dir=str(tmp_path / "run"))
    cfg.env.num_envs = 4
    cfg.runner.num_steps_per_env = 8
    cfg.runner.max_iterations = 2
    cfg.policy.actor_hidden_dims = cfg.policy.critic_hidden_dims = [16]
    cfg.recovery_probe = RecoveryProbeCfg(
        interval=2, clips=1, push_trials=1, fallen_trials=1, fallen_window_s=0.3, min_window_s=0.2
    )
    train(cfg)
    events = EventAccumulator(str(tmp_path / "run")).Reload()
    tags = events.Tags()["scalars"]
    assert "recovery/push_recovered_0.15" in tags and "recovery/fallen_got_up" in tags
    assert [e.step for e in events.Scalars("recovery/fallen_got_up")] == [
        1
    ]  # after iteration 2 only


def test_ghost_is_the_reference_moved_to_the_robots_pelvis_and_heading():
    """A robot that is the reference turned and shifted in the world has the ghost on top of it."""
    gen = torch.Generator().manual_seed(2)
    T = 5
    ref = torch.cat(
        [
            torch.randn(T, 3, generator=gen),
            torch.nn.functional.normalize(torch.randn(T, 4, generator=gen)),
            torch.randn(T, 29, generator=gen),
        ],
        1,
    )
    turn = quat_from_yaw(torch.full((T,), 1.3))
    shift = torch.tensor([2.0, -1.0, 0.0])
    robot = torch.cat(
        [quat_rotate(turn, ref[:, :3]) + shift, quat_mul(turn, ref[:, 3:7]), ref[:, 7:]], 1
    )
    ghost = ghost_qpos(robot, ref)
    torch.testing.assert_close(ghost[:, :3], robot[:, :3])
    torch.testing.assert_close(ghost[:, 7:], robot[:, 7:])
    torch.testing.assert_close(
        (ghost[:, 3:7] * robot[:, 3:7]).sum(-1).abs(), torch.ones(T)
    )  # same rotation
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
    for key, values in [
        ("joint_stiffness", ROBOT.kp),
        ("joint_damping", ROBOT.kd),
        ("default_joint_pos", ROBOT.default_joint_pos),
        ("action_scale", ROBOT.action_scale),
    ]:
        np.testing.assert_allclose([float(v) for v in meta[key].split(",")], values, rtol=1e-5)
    state = read_checkpoint(ckpt)
    assert meta["observation_names"].split(",") == [
        name for name, _ in state["obs_layout"]["actor"]
    ]
    assert meta["anchor_body_name"] == "torso_link"
    assert meta["body_names"].split(",") == list(ROBOT.tracked_bodies)

    policy = inference_policy(state)
    session = ort.InferenceSession(str(out))
    gen = torch.Generator().manual_seed(1)
    for batch in (1, 16):
        obs = 2.0 * torch.randn(
            batch, sum(map(int, meta["observation_dims"].split(","))), generator=gen
        )
        with torch.inference_mode():
            expected = policy(TensorDict({"actor": obs}, batch_size=[batch])).numpy()
        got = session.run(["actions"], {"obs": obs.numpy()})[0]
        np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())


# --------------------------------------------------------------------------------------- CLI


def test_cli_eval_writes_json_and_csv_and_play_renders(ckpt, lib, tmp_path):
    cli = CliRunner()
    report = tmp_path / "report.json"
    table = tmp_path / "clips.csv"
    result = cli.invoke(
        app,
        [
            "eval",
            str(ckpt),
            "--motions",
            lib,
            "--json-out",
            str(report),
            "--csv",
            str(table),
            "--push",
            "5",
            "--push-time",
            "0.2",
            "--push-window",
            "0.4",
            "--trials",
            "2",
            "--fallen",
            "2",
            "--fallen-window",
            "1.0",
            "--device",
            "cpu",
        ],
    )
    assert result.exit_code == 0, result.output
    assert "MPBPE" in result.output and "push recovery, 5 m/s (4 trials" in result.output
    assert "fallen starts (2 trials" in result.output and "skipped" in result.output
    data = json.loads(report.read_text())
    assert [c["clip"] for c in data["clips"]] == ["walk", "sway", "short"]  # the nominal table only
    assert data["overall"]["clips"] == 3 and 0.0 <= data["overall"]["success_rate"] <= 1.0
    push = data["push"]
    assert push["skipped_clips"] == ["short"]  # cannot hold a 0.4 s window after 0.2 s
    assert [t["clip"] for t in push["trials"]] == ["walk", "walk", "sway", "sway"]
    s = push["summary"]
    assert s["trials"] == 4 and s["tracking"]["clips"] == 4
    for key in ("0.15", "0.25"):
        parts = [s[key][k]["k"] for k in ("recovered", "never_exceeded", "failed")]
        assert sum(parts) == 4 and s[key]["recovered"]["n"] == 4
    fallen = data["fallen"]
    assert fallen["skipped_clips"] == ["sway", "short"]  # under 1 s
    assert fallen["summary"]["trials"] == 2 and fallen["summary"]["got_up"]["n"] == 2
    rows = table.read_text().splitlines()
    assert rows[0].startswith("clip,trial,frames,") and len(rows) == 4
    assert math.isclose(float(rows[1].split(",")[4]), data["clips"][0]["mpbpe_mm"])

    result = cli.invoke(app, ["eval", str(ckpt), "--motions", lib, "--clip", "short", "--json"])
    assert result.exit_code == 0, result.output
    assert [c["clip"] for c in json.loads(result.output)["clips"]] == ["short"]

    video = tmp_path / "short.mp4"
    result = cli.invoke(
        app,
        ["play", str(ckpt), "--motions", lib, *small_video_args("short", video)],
    )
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
    refused(
        ["eval", str(other_obs), "--motions", lib],
        "observations command(58), anchor_pos(3), base_lin_vel(3)",
    )

    foreign = write_library(tmp_path / "foreign.h5", [("walk", 20, 0.4)])
    with h5py.File(foreign, "r+") as h:  # a library retargeted for another robot
        h.attrs["robot_fingerprint"] = "fedcba9876543210"
    refused(["eval", str(ckpt), "--motions", foreign], "was written for robot fedcba9876543210")
    refused(["eval", str(ckpt), "--motions", lib, "--clip", "moonwalk"], "no clip named 'moonwalk'")
    refused(
        ["play", str(ckpt), "--motions", lib, "--clip", "moonwalk", "-o", str(tmp_path / "a.mp4")],
        "no clip named 'moonwalk'",
    )
    refused(
        ["play", str(ckpt), "--motions", lib, "--clip", "walk", "-o", str(tmp_path / "a.avi")],
        ".mp4 or .gif",
    )
    refused(["eval", str(ckpt), "--motions", lib, "--push", "-1"], "non-negative")
    refused(
        ["eval", str(ckpt), "--motions", lib, "--push", "5", "--push-window", "9"],
        "no clip is long enough for the push test",
    )
    refused(
        ["eval", str(ckpt), "--motions", lib, "--push", "5", "--clip", "short"],
        "a clip needs at least",
    )
    refused(["eval", str(ckpt), "--motions", lib, "--push-time", "1"], "need --push SPEED")
    refused(["eval", str(ckpt), "--motions", lib, "--fallen", "0"], "trials must be at least 1")
    refused(
        ["eval", str(ckpt), "--motions", lib, "--fallen", "1", "--clip", "short"],
        "no clip is long enough for the fallen-start test",
    )
    refused(
        ["eval", str(ckpt), "--motions", lib, "--device", "tpu"], "--device must be cpu or cuda"
    )


def test_a_gpu_trained_policy_is_judged_with_the_physics_of_the_eval_device(
    ckpt, lib, tmp_path, monkeypatch
):
    """The checkpoint's config says MuJoCo Warp (trained on a GPU); evaluated on the CPU it gets CPU
    MuJoCo (backend auto), not Warp's slow CPU device."""
    from stubborn.trainer.evaluate import evaluate_checkpoint

    state = load_checkpoint(ckpt)
    state["config"]["env"]["backend"] = "warp"
    gpu_trained = tmp_path / "gpu_trained.pt"
    torch.save(state, gpu_trained)
    seen = []
    original = TrackingEnv.__init__

    def spy(self, *args, **kwargs):
        original(self, *args, **kwargs)
        seen.append(type(self.backend))

    monkeypatch.setattr(TrackingEnv, "__init__", spy)
    report = evaluate_checkpoint(gpu_trained, lib, clips=["short"], num_envs=1)
    assert seen == [MujocoCpuBackend] and [c.clip for c in report.clips] == ["short"]
    result = CliRunner().invoke(app, ["eval", str(ckpt), "--motions", lib, "--backend", "gpu"])
    assert result.exit_code == 2 and "--backend must be auto, cpu or warp" in result.output


def test_cli_eval_on_a_full_disk_and_on_sigterm(ckpt, lib, tmp_path, monkeypatch):
    """A report the disk refuses is one error (the old report stays); SIGTERM stops eval with
    no report and exit code 143."""
    import os
    import signal

    from stubborn.motionlib import files
    from stubborn.trainer import evaluate

    cli = CliRunner()
    report = tmp_path / "report.json"
    report.write_text("old")
    args = ["eval", str(ckpt), "--motions", lib, "--clip", "short", "--json-out", str(report)]
    monkeypatch.setattr(files, "free_bytes", lambda path: 0)
    result = cli.invoke(app, args)
    assert result.exit_code == 2, result.output
    line = result.output.strip().splitlines()[-1]
    assert line.startswith(f"error: {report}: no space left on the device: needs ")
    assert report.read_text() == "old" and sorted(tmp_path.iterdir()) == [report]
    monkeypatch.undo()

    def terminated(*args, **kwargs):  # the scheduler's SIGTERM arrives mid-evaluation
        os.kill(os.getpid(), signal.SIGTERM)
        raise AssertionError("SIGTERM did not stop the evaluation")

    monkeypatch.setattr(evaluate, "evaluate_checkpoint", terminated)
    report.unlink()
    result = cli.invoke(app, args)
    assert result.exit_code == 128 + signal.SIGTERM, result.output
    assert "stopped (SIGTERM)" in result.output and not report.exists()
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the handler is gone again
