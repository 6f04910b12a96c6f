"""The tracking env and its MuJoCo CPU backend: terminations vs time-outs, yaw invariance, rewards
at the reference, diverged physics, and that the backend's body kinematics are MuJoCo's."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest
import torch

from stubborn.trainer.config import EnvCfg
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.physics import MujocoCpuBackend, PhysicsParams
from stubborn.trainer.torch_math import quat_from_yaw, quat_mul, quat_rotate, quat_rotate_inverse
from tests.fixtures.libraries import ROBOT, write_library


@pytest.fixture(scope="module")
def libs(tmp_path_factory):
    d = tmp_path_factory.mktemp("libs")
    clips = [("walk", 80, 0.4), ("sway", 60, 0.0)]
    return {
        "base": write_library(d / "base.h5", clips),
        "rotated": write_library(d / "rotated.h5", clips, yaw=2.1, shift=(3.0, -1.5, 0.2)),
        "floating": write_library(d / "floating.h5", [("float", 400, 0.0)], height=1.6),
        "short": write_library(d / "short.h5", [("a", 10, 0.0), ("b", 30, 0.2)]),
    }


def quiet_cfg(num_envs: int, **changes) -> EnvCfg:
    """No observation noise, no randomization, no pushes: deterministic physics for the checks."""
    cfg = EnvCfg(num_envs=num_envs)
    cfg.observations.noise_enabled = False
    cfg.domain_rand.enabled = False
    cfg.push.enabled = False
    return dataclasses.replace(cfg, **changes)


# ------------------------------------------------------------------------------- terminations


def test_pt_terminations_are_dones_not_time_outs(libs):
    """Robot dropped from a floating reference: unstable every step, PT ends episodes at rate
    p_term per unstable step (paper Eq. (2)); every such done has time_outs False."""
    cfg = quiet_cfg(32)
    cfg.termination.p_term = 0.05  # 10x the paper's, so that the rate is measured in a short test
    env = TrackingEnv(cfg, libs["floating"], seed=3)
    zero = torch.zeros(32, env.num_actions)
    unstable = terminated = 0
    for _ in range(120):
        frame_before = env.frame.clone()
        _, _, dones, extras = env.step(zero)
        n_unstable = round(float(extras["log"]["/tracking/unstable_fraction"]) * 32)
        pt = dones & ~extras["time_outs"]
        clip_end = env.frames_left[frame_before + 1] == 0
        assert not bool((extras["time_outs"] & ~clip_end).any())  # only clip ends time out here
        unstable += n_unstable
        terminated += int(pt.sum())
    rate = terminated / unstable
    sigma = math.sqrt(0.05 * 0.95 / unstable)
    assert unstable > 2000
    assert abs(rate - 0.05) < 4 * sigma, (rate, unstable)


def test_no_termination_below_threshold_and_hard_termination(libs):
    cfg = quiet_cfg(16)
    cfg.termination.p_term = 1.0  # a single unstable step would end the episode
    env = TrackingEnv(cfg, libs["base"], seed=0)
    for _ in range(2):  # 40 ms after a reset at the reference the robot is nowhere near 0.25 m off
        _, _, dones, extras = env.step(torch.zeros(16, env.num_actions))
        assert float(extras["log"]["/tracking/unstable_fraction"]) == 0.0
        assert not bool((dones & ~extras["time_outs"]).any())

    cfg = quiet_cfg(16)
    cfg.termination.probabilistic = False  # the paper's "w/o PT": done as soon as unstable
    env = TrackingEnv(cfg, libs["floating"], seed=0)
    total_unstable = total_done = 0
    for _ in range(40):
        _, _, dones, extras = env.step(torch.zeros(16, env.num_actions))
        total_unstable += round(float(extras["log"]["/tracking/unstable_fraction"]) * 16)
        total_done += int((dones & ~extras["time_outs"]).sum())
    assert total_unstable > 0 and total_done == total_unstable


def test_clip_end_and_t_max_are_time_outs(libs):
    cfg = quiet_cfg(12)
    cfg.termination.p_term = 0.0
    env = TrackingEnv(cfg, libs["short"], seed=1)
    for _ in range(40):
        frame_before = env.frame.clone()
        _, _, dones, extras = env.step(torch.zeros(12, env.num_actions))
        assert torch.equal(dones, extras["time_outs"])
        # exactly the envs whose reference reached the last frame of its clip
        assert torch.equal(dones, env.frames_left[frame_before + 1] == 0)
        assert bool(
            (env.frames_left[env.frame] > 0).all()
        )  # new episodes never start on a last frame

    cfg = quiet_cfg(12, episode_length=5)
    cfg.sampling.t_max = 5
    cfg.termination.p_term = 0.0
    env = TrackingEnv(cfg, libs["floating"], seed=1)
    for _ in range(15):
        length_before, frame_before = env.episode_length_buf.clone(), env.frame.clone()
        _, _, dones, extras = env.step(torch.zeros(12, env.num_actions))
        assert torch.equal(dones, extras["time_outs"])
        assert torch.equal(
            dones, (length_before + 1 >= 5) | (env.frames_left[frame_before + 1] == 0)
        )


# ---------------------------------------------------------------------------------- invariance


def perturbed_state(env: TrackingEnv, gen: torch.Generator):
    """A robot state near the reference: offset root, joints, velocities (qpos, qvel)."""
    ref = env.reference(env.frame)
    n, J = env.num_envs, env.num_actions
    pos = ref.root_pos + 0.1 * torch.randn(n, 3, generator=gen)
    quat = quat_mul(quat_from_yaw(0.4 * torch.randn(n, generator=gen)), ref.root_quat)
    tilt = torch.nn.functional.normalize(
        torch.cat([torch.ones(n, 1), 0.1 * torch.randn(n, 3, generator=gen)], 1)
    )
    quat = quat_mul(tilt, quat)
    joints = ref.tracking.joint_pos + 0.2 * torch.randn(n, J, generator=gen)
    lin = ref.root_lin_vel + 0.3 * torch.randn(n, 3, generator=gen)
    ang_b = 0.5 * torch.randn(n, 3, generator=gen)
    jv = ref.tracking.joint_vel + torch.randn(n, J, generator=gen)
    return pos, quat, joints, lin, ang_b, jv


def test_observations_and_rewards_invariant_to_world_yaw_and_shift(libs):
    """Rotating the whole world (reference and robot) about z by 2.1 rad and shifting it by
    (3, -1.5, 0.2) m changes no observation, reward or termination error (paper Appendix)."""
    yaw, shift = 2.1, torch.tensor([3.0, -1.5, 0.2])
    cfg = quiet_cfg(8)
    envs = [TrackingEnv(cfg, libs[k], seed=0) for k in ("base", "rotated")]
    frames = torch.tensor([0, 5, 17, 33, 70, 85, 100, 120])
    for env in envs:
        env.reset(torch.arange(8), start_frames=frames)
    pos, quat, joints, lin, ang_b, jv = perturbed_state(envs[0], torch.Generator().manual_seed(5))
    q_yaw = quat_from_yaw(torch.full((8,), yaw))
    states = [
        (pos, quat, lin),
        (quat_rotate(q_yaw, pos) + shift, quat_mul(q_yaw, quat), quat_rotate(q_yaw, lin)),
    ]
    outputs = []
    for env, (p, q, v) in zip(envs, states):
        env.backend.set_state(
            torch.arange(8), torch.cat([p, q, joints], 1), torch.cat([v, ang_b, jv], 1)
        )
        env.actions = 0.1 * torch.ones(8, env.num_actions)
        robot, ref, rewards, term = env.evaluate()
        obs = env.compute_observations(robot, ref)
        outputs.append((obs["actor"], obs["critic"], rewards, term.err_z, term.err_quat))
    (a0, c0, r0, z0, q0), (a1, c1, r1, z1, q1) = outputs
    torch.testing.assert_close(a0, a1, atol=2e-4, rtol=1e-4)
    torch.testing.assert_close(c0, c1, atol=2e-4, rtol=1e-4)
    for key in r0:
        torch.testing.assert_close(r0[key], r1[key], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(z0, z1, atol=1e-5, rtol=0)
    torch.testing.assert_close(q0, q1, atol=1e-4, rtol=0)
    assert float(r0["total"].abs().max()) > 0  # the states differ from the reference


def test_tracking_rewards_are_one_at_the_reference_state(libs):
    cfg = quiet_cfg(6)
    env = TrackingEnv(cfg, libs["base"], seed=0)
    frames = torch.tensor([0, 10, 40, 79, 90, 130])
    env.reset(torch.arange(6), start_frames=frames)
    ref = env.reference(env.frame)
    qpos = torch.cat([ref.root_pos, ref.root_quat, ref.tracking.joint_pos], 1)
    qvel = torch.cat(
        [
            ref.root_lin_vel,
            quat_rotate_inverse(ref.root_quat, ref.root_ang_vel),
            ref.tracking.joint_vel,
        ],
        1,
    )
    env.backend.set_state(torch.arange(6), qpos, qvel)
    robot, ref, rewards, term = env.evaluate()
    dt = cfg.rewards.dt
    r = cfg.rewards
    for key, weight in [
        ("joint_pos", r.joint_pos.weight),
        ("joint_vel", r.joint_vel.weight),
        ("body_lin_vel", r.body_lin_vel.weight),
        ("body_ang_vel", r.body_ang_vel.weight),
        ("body_pos_rel", r.body_pos_rel.weight),
    ]:
        torch.testing.assert_close(rewards[key], torch.full((6,), weight * dt), atol=1e-5, rtol=0)
    assert float(rewards["action_rate"].abs().max()) == 0.0
    assert float(rewards["undesired_contacts"].abs().max()) == 0.0
    assert float(term.err_z.abs().max()) < 1e-5 and float(term.err_quat.max()) < 1e-3
    torch.testing.assert_close(robot.body_pos, ref.tracking.body_pos, atol=1e-5, rtol=0)


# ------------------------------------------------------------------------------------- physics


def test_exploded_env_is_reset_and_counted(libs, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its instability warning to ./MUJOCO_LOG.TXT
    cfg = quiet_cfg(4)
    env = TrackingEnv(cfg, libs["base"], seed=0)
    qpos, qvel = env.backend.qpos.clone(), env.backend.qvel.clone()
    qvel[2, 6:] = 1e6  # a joint spinning at 1e6 rad/s: the step explodes
    env.backend.set_state(torch.arange(4), qpos, qvel)
    obs, rewards, dones, extras = env.step(torch.zeros(4, env.num_actions))
    assert dones.tolist() == [False, False, True, False]
    assert bool(extras["time_outs"][2])  # not a termination: PPO bootstraps, no penalty learned
    assert env.num_diverged == 1 and float(extras["log"]["/physics/diverged_resets_total"]) == 1.0
    assert bool(torch.isfinite(obs["critic"]).all()) and bool(torch.isfinite(rewards).all())
    assert float(env.backend.qvel.abs().max()) < 100.0
    env.step(torch.zeros(4, env.num_actions))  # and the run goes on
    assert env.num_diverged == 1 and not bool(env.backend.diverged.any())


def test_backend_kinematics_match_mujoco_and_params_apply():
    be = MujocoCpuBackend(ROBOT, 3, ROBOT.tracked_bodies, nthread=2)
    targets = torch.as_tensor(ROBOT.default_joint_pos, dtype=torch.float32).expand(3, 4, 29) + 0.3
    for _ in range(25):
        be.step(targets)
    m, d = be.model, mujoco.MjData(be.model)
    d.qpos[:] = be._state[1, be._qpos_cols]
    d.qvel[:] = be._state[1, be._qvel_cols]
    mujoco.mj_forward(m, d)
    ids = [m.body(b).id for b in be.body_names]
    np.testing.assert_allclose(be.body_pos_w[1].numpy(), d.xpos[ids], atol=1e-5)
    np.testing.assert_allclose(
        np.abs((be.body_quat_w[1].numpy() * d.xquat[ids]).sum(-1)), 1.0, atol=1e-5
    )
    vel = np.zeros((len(ids), 6))
    for k, b in enumerate(ids):
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_XBODY, b, vel[k], 0)
    np.testing.assert_allclose(be.body_ang_vel_w[1].numpy(), vel[:, :3], atol=1e-4)
    np.testing.assert_allclose(be.body_lin_vel_w[1].numpy(), vel[:, 3:], atol=1e-4)
    # Feet carry the robot's weight through the floor contact sensors (robot on the floor).
    total = be.contact_forces[1].norm(dim=-1).sum()
    assert float(total) > 0.5 * float(m.body_mass.sum()) * 9.81

    params = PhysicsParams.nominal(1, 29, len(be.link_names))
    params.base_mass_add[:] = 3.0
    params.kp_scale[:] = 1.2
    params.friction[:] = 0.7
    be.set_params(torch.tensor([2]), params)
    assert be.models[2].body_mass.sum() == pytest.approx(m.body_mass.sum() + 3.0)
    np.testing.assert_allclose(be.models[2].actuator_gainprm[:, 0], 1.2 * m.actuator_gainprm[:, 0])
    assert be.models[2].geom_friction[m.geom("floor").id, 0] == pytest.approx(0.7)
    assert be.models[0].body_mass.sum() == pytest.approx(m.body_mass.sum())


def test_reset_orientation_noise_is_zyx_euler():
    from stubborn.trainer.env.randomization import quat_from_rpy

    rpy = torch.randn(50, 3, dtype=torch.float64)

    def axis(i, a):
        return torch.cat(
            [torch.cos(a / 2)[:, None], torch.eye(3, dtype=a.dtype)[i] * torch.sin(a / 2)[:, None]],
            1,
        )

    expected = quat_mul(axis(2, rpy[:, 2]), quat_mul(axis(1, rpy[:, 1]), axis(0, rpy[:, 0])))
    torch.testing.assert_close(quat_from_rpy(rpy), expected)


# -------------------------------------------------------------------------------- observations


def expected_terms(env: TrackingEnv) -> dict[str, torch.Tensor]:
    """Every observation term computed from its definition with rotation matrices, independently of
    trainer.observations (yaw-aligned frames of the paper Appendix)."""
    from stubborn.trainer.torch_math import quat_to_matrix, yaw_from_quat

    be, N = env.backend, env.num_envs
    q, v = be.qpos, be.qvel
    ref = env.reference(env.frame)

    def rz(quat):
        psi = yaw_from_quat(quat)
        c, s, z, o = torch.cos(psi), torch.sin(psi), torch.zeros_like(psi), torch.ones_like(psi)
        return torch.stack([c, -s, z, s, c, z, z, z, o], -1).view(-1, 3, 3)

    def aligned(root_pos, root_quat, pos_w, quat_w):
        yaw_t = rz(root_quat).transpose(1, 2)[:, None]
        return (yaw_t @ (pos_w - root_pos[:, None])[..., None])[..., 0], yaw_t @ quat_to_matrix(
            quat_w
        )

    p, R = aligned(q[:, :3], q[:, 3:7], be.body_pos_w, be.body_quat_w)
    # the reference's world bodies: its yaw-aligned table rotated back by its own heading
    p_ref, R_ref = ref.tracking.body_pos, quat_to_matrix(ref.tracking.body_quat)
    a = env.anchor
    rel = p_ref[:, a] - p[:, a]
    rel[:, 2] += ref.root_pos[:, 2] - q[:, 2]
    R_root = quat_to_matrix(q[:, 3:7])
    rot6d = lambda m: torch.cat([m[..., :, 0], m[..., :, 1]], -1)  # noqa: E731
    return {
        "command": torch.cat([ref.tracking.joint_pos, ref.tracking.joint_vel], 1),
        "anchor_pos": (R[:, a].transpose(1, 2) @ rel[..., None])[..., 0],
        "anchor_ori": rot6d(R[:, a].transpose(1, 2) @ R_ref[:, a]),
        "base_ang_vel": v[:, 3:6],
        "projected_gravity": -R_root[:, 2, :],
        "joint_pos": q[:, 7:] - torch.as_tensor(ROBOT.default_joint_pos, dtype=torch.float32),
        "joint_vel": v[:, 6:],
        "actions": env.actions,
        "body_pos": p.reshape(N, -1),
        "body_ori": rot6d(R).reshape(N, -1),
        "base_lin_vel": (R_root.transpose(1, 2) @ v[:, :3, None])[..., 0],
        "contacts": (be.contact_forces.norm(dim=-1) > 1.0).float(),
    }


@pytest.mark.parametrize("actor_anchor_pos", [False, True])
def test_every_named_observation_slice_holds_its_term(libs, actor_anchor_pos):
    import dataclasses as dc

    from stubborn.trainer.env.observations import ObservationsCfg

    cfg = quiet_cfg(6)
    cfg.observations.anchor_pos.actor = actor_anchor_pos
    env = TrackingEnv(cfg, libs["base"], seed=0)
    env.reset(torch.arange(6), start_frames=torch.tensor([0, 7, 20, 50, 85, 110]))
    pos, quat, joints, lin, ang_b, jv = perturbed_state(env, torch.Generator().manual_seed(3))
    env.backend.set_state(
        torch.arange(6), torch.cat([pos, quat, joints], 1), torch.cat([lin, ang_b, jv], 1)
    )
    for _ in range(3):  # some steps so that contact forces and actions are not all zero
        env.step(0.3 * torch.randn(6, env.num_actions, generator=torch.Generator().manual_seed(4)))
    robot, ref, _, _ = env.evaluate()
    obs = env.compute_observations(robot, ref)
    expected = expected_terms(env)
    assert set(expected) == {f.name for f in dc.fields(ObservationsCfg) if "func" in f.metadata}
    actor_names = [n for n, _ in env.obs_layout["actor"]]
    assert ("anchor_pos" in actor_names) == actor_anchor_pos
    assert {"body_pos", "base_lin_vel", "contacts"}.isdisjoint(
        actor_names
    )  # privileged: critic only
    assert obs["actor"].shape[1] == (160 if actor_anchor_pos else 157)
    assert [n for n, _ in env.obs_layout["critic"]] == list(expected) and obs["critic"].shape[
        1
    ] == 319
    assert float(expected["contacts"].sum()) > 0 and float(expected["actions"].abs().sum()) > 0
    for group in ("actor", "critic"):
        col = 0
        for name, size in env.obs_layout[group]:
            torch.testing.assert_close(
                obs[group][:, col : col + size],
                expected[name],
                atol=1e-5,
                rtol=1e-5,
                msg=f"{group} columns {col}:{col + size} ({name})",
            )
            col += size
        assert col == obs[group].shape[1]


def test_actor_noise_follows_the_terms(libs):
    """Each actor column gets exactly its term's U(-a, a); the critic none."""
    cfg = quiet_cfg(64)
    cfg.observations.noise_enabled = True
    env = TrackingEnv(cfg, libs["base"], seed=0)
    robot, ref, _, _ = env.evaluate()
    clean = torch.cat([expected_terms(env)[n] for n, _ in env.obs_layout["actor"]], 1)
    obs = env.compute_observations(robot, ref)
    torch.testing.assert_close(
        obs["critic"],
        torch.cat([expected_terms(env)[n] for n, _ in env.obs_layout["critic"]], 1),
        atol=1e-5,
        rtol=1e-5,
    )
    dev = (obs["actor"] - clean).abs().amax(0)
    col = 0
    for name, size in env.obs_layout["actor"]:
        a = getattr(cfg.observations, name).noise
        assert float(dev[col : col + size].max()) <= a + 1e-5, name
        if a > 0:
            assert float(dev[col : col + size].min()) > 0.5 * a, name  # 64 draws reach near a
        col += size


def test_perfect_tracking_with_a_heading_offset_is_stable(libs):
    """The robot in the reference state turned 120 degrees about its root: PT never flags it."""
    cfg = quiet_cfg(5)
    cfg.termination.p_term = 1.0
    env = TrackingEnv(cfg, libs["base"], seed=0)
    env.reset(torch.arange(5), start_frames=torch.tensor([0, 10, 40, 90, 120]))
    ref = env.reference(env.frame)
    turn = quat_from_yaw(torch.full((5,), math.radians(120.0)))
    quat = quat_mul(turn, ref.root_quat)
    qpos = torch.cat([ref.root_pos, quat, ref.tracking.joint_pos], 1)
    env.backend.set_state(torch.arange(5), qpos, torch.zeros(5, 6 + env.num_actions))
    robot, ref, rewards, term = env.evaluate()
    assert not bool(term.unstable.any()) and float(term.err_quat.max()) < 1e-3
    torch.testing.assert_close(robot.body_pos, ref.tracking.body_pos, atol=1e-5, rtol=0)


def test_library_value_checks_can_be_skipped(tmp_path):
    """A joint angle far outside its range (written behind the writer's back) stops the env at
    open; ``verify_library=False`` (``stubborn train --no-verify``) opens it anyway."""
    import h5py

    from stubborn.motionlib.library import LibraryError

    path = write_library(tmp_path / "bad.h5", [("walk", 40, 0.3)])
    with h5py.File(path, "r+") as h:
        h["frames/joint_pos"][7, 3] = 40.0  # rad: far outside the knee's range
    with pytest.raises(LibraryError, match="frame 7"):
        TrackingEnv(quiet_cfg(2), path)
    env = TrackingEnv(quiet_cfg(2, verify_library=False), path)
    assert env.num_envs == 2


def test_perturbation_warmup_starts_at_the_reference_without_pushes_or_randomization(
    libs, monkeypatch
):
    """``env.perturbed`` False (the runner's perturbation warm-up): episodes start exactly at the
    reference state, nothing is pushed and no physics parameters are drawn; True perturbs again."""
    cfg = EnvCfg(num_envs=6)
    cfg.push.interval_s = (0.02, 0.02)  # a push due at every step once perturbed
    env = TrackingEnv(cfg, libs["base"], seed=0)
    from stubborn.trainer.env import randomization as rnd

    calls = {"push": 0, "params": 0}
    real_push, real_params = rnd.push, rnd.physics_params

    def push(*args, **kwargs):
        calls["push"] += 1
        return real_push(*args, **kwargs)

    def params(*args, **kwargs):
        calls["params"] += 1
        return real_params(*args, **kwargs)

    monkeypatch.setattr(rnd, "push", push)
    monkeypatch.setattr(rnd, "physics_params", params)

    def start_offsets():
        env.reset(torch.arange(6), start_frames=torch.tensor([0, 10, 40, 79, 90, 130]))
        ref = env.reference(env.frame)
        return float((env.backend.qpos[:, :3] - ref.root_pos).abs().max()), float(
            (env.backend.qpos[:, 7:] - ref.tracking.joint_pos).abs().max()
        )

    env.perturbed = False
    assert start_offsets() == pytest.approx((0.0, 0.0), abs=1e-6)
    env.step(torch.zeros(6, env.num_actions))
    assert calls == {"push": 0, "params": 0}
    assert not bool(env.delay.any())
    env.perturbed = True
    root, joints = start_offsets()
    assert root > 1e-3 and joints > 1e-3  # BeyondMimic's reset noise is back
    env.step(torch.zeros(6, env.num_actions))
    assert calls == {"push": 1, "params": 1}
