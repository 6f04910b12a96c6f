"""Pure maths of the trainer: quaternions and the yaw-aligned frame, probabilistic termination,
adaptive sampling and the reward table (paper Method Eqs. (1)-(6), Appendix, Algorithm 1)."""

from __future__ import annotations

import math

import pytest
import torch

from stubborn.trainer.env.rewards import RewardCfg, RewardInputs, TrackingState, compute_rewards
from stubborn.trainer.env.sampling import (
    AdaptiveSampler,
    AdaptiveSamplingCfg,
    EpisodeErrorTracker,
    keypoint_error,
)
from stubborn.trainer.env.termination import (
    TerminationCfg,
    probabilistic_termination,
    termination_at,
)
from stubborn.trainer.torch_math import (
    projected_gravity,
    quat_conj,
    quat_error_angle,
    quat_from_yaw,
    quat_mul,
    quat_rotate,
    quat_rotate_inverse,
    quat_to_matrix,
    quat_to_rot6d,
    to_yaw_frame,
    yaw_align,
    yaw_from_quat,
)

F64 = torch.float64


def gen(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def rand_quat(*shape: int, g: torch.Generator) -> torch.Tensor:
    return torch.nn.functional.normalize(torch.randn(*shape, 4, generator=g, dtype=F64), dim=-1)


def quat_axis(axis: int, angle: torch.Tensor) -> torch.Tensor:
    """Rotation about the x (0), y (1) or z (2) axis."""
    q = torch.zeros(*angle.shape, 4, dtype=angle.dtype)
    q[..., 0] = torch.cos(angle / 2)
    q[..., 1 + axis] = torch.sin(angle / 2)
    return q


def same_rotation(a: torch.Tensor, b: torch.Tensor, atol: float = 1e-9) -> bool:
    """q and -q are the same rotation."""
    return bool(((a - b).abs().amax(-1) < atol).logical_or((a + b).abs().amax(-1) < atol).all())


# ---------------------------------------------------------------- torch_math


def test_quat_rotate_mul_conj_agree_with_matrices():
    g = gen(1)
    a, b = rand_quat(64, g=g), rand_quat(64, g=g)
    v = torch.randn(64, 3, generator=g, dtype=F64)
    ra, rb = quat_to_matrix(a), quat_to_matrix(b)
    torch.testing.assert_close(quat_rotate(a, v), (ra @ v[..., None])[..., 0])
    torch.testing.assert_close(
        quat_rotate_inverse(a, v), (ra.transpose(-1, -2) @ v[..., None])[..., 0]
    )
    torch.testing.assert_close(quat_to_matrix(quat_mul(a, b)), ra @ rb)
    torch.testing.assert_close(
        quat_mul(a, quat_conj(a)), torch.tensor([1.0, 0, 0, 0], dtype=F64).expand(64, 4)
    )
    # broadcasting a root quaternion (N, 1, 4) over bodies (N, B, 3)
    vb = torch.randn(64, 5, 3, generator=g, dtype=F64)
    torch.testing.assert_close(quat_rotate(a[:, None], vb), (ra[:, None] @ vb[..., None])[..., 0])
    rot6d = quat_to_rot6d(a)
    torch.testing.assert_close(rot6d, torch.cat((ra[..., 0], ra[..., 1]), -1))
    torch.testing.assert_close(quat_to_rot6d(-a), rot6d)


def test_yaw_of_composed_zyx_is_psi():
    g = gen(2)
    n = 500
    psi = (torch.rand(n, generator=g, dtype=F64) * 2 - 1) * (math.pi - 1e-6)
    theta = (torch.rand(n, generator=g, dtype=F64) * 2 - 1) * 1.5  # away from +-pi/2
    phi = (torch.rand(n, generator=g, dtype=F64) * 2 - 1) * math.pi
    q = quat_mul(quat_mul(quat_axis(2, psi), quat_axis(1, theta)), quat_axis(0, phi))
    torch.testing.assert_close(yaw_from_quat(q), psi)
    torch.testing.assert_close(yaw_from_quat(-q), psi)
    assert same_rotation(quat_from_yaw(psi), quat_axis(2, psi))


def test_quat_error_angle_eq1_and_small_angles():
    g = gen(3)
    q1, q2 = rand_quat(200, g=g), rand_quat(200, g=g)
    expected = 2 * torch.arccos((q1 * q2).sum(-1).abs())  # paper Eq. (1), float64
    torch.testing.assert_close(quat_error_angle(q1, q2), expected)
    torch.testing.assert_close(quat_error_angle(q1, -q2), expected)
    assert torch.all(quat_error_angle(q1, q1) < 1e-7)
    # float32: a 1e-4 rad error is resolved (arccos would read it as 0)
    small = torch.full((200,), 1e-4, dtype=F64)
    q1f = q1.float()
    q2f = quat_mul(q1, quat_axis(1, small)).float()
    torch.testing.assert_close(quat_error_angle(q1f, q2f), small.float(), rtol=2e-2, atol=0)
    assert torch.isfinite(quat_error_angle(q1f, q1f)).all()


def test_projected_gravity():
    ident = torch.tensor([[1.0, 0, 0, 0]])
    torch.testing.assert_close(projected_gravity(ident), torch.tensor([[0.0, 0, -1]]))
    # pitched forward by +90 deg about y: gravity points along +x of the body
    q = quat_axis(1, torch.tensor([math.pi / 2]))
    torch.testing.assert_close(projected_gravity(q), torch.tensor([[1.0, 0, 0]]), atol=1e-6, rtol=0)


def random_world(g: torch.Generator, n: int = 32, b: int = 6) -> dict[str, torch.Tensor]:
    return {
        "root_pos_w": torch.randn(n, 3, generator=g, dtype=F64),
        "root_quat_w": rand_quat(n, g=g),
        "body_pos_w": torch.randn(n, b, 3, generator=g, dtype=F64),
        "body_quat_w": rand_quat(n, b, g=g),
        "body_lin_vel_w": torch.randn(n, b, 3, generator=g, dtype=F64),
        "body_ang_vel_w": torch.randn(n, b, 3, generator=g, dtype=F64),
        "joint_pos": torch.randn(n, 29, generator=g, dtype=F64) * 0.1,
        "joint_vel": torch.randn(n, 29, generator=g, dtype=F64),
    }


def move_world(
    world: dict[str, torch.Tensor], alpha: torch.Tensor, shift: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Rotate everything about world z by alpha (N,) and then translate by shift (N, 3)."""
    qz = quat_from_yaw(alpha)
    out = dict(world)
    out["root_pos_w"] = quat_rotate(qz, world["root_pos_w"]) + shift
    out["root_quat_w"] = quat_mul(qz, world["root_quat_w"])
    out["body_pos_w"] = quat_rotate(qz[:, None], world["body_pos_w"]) + shift[:, None]
    out["body_quat_w"] = quat_mul(qz[:, None], world["body_quat_w"])
    out["body_lin_vel_w"] = quat_rotate(qz[:, None], world["body_lin_vel_w"])
    out["body_ang_vel_w"] = quat_rotate(qz[:, None], world["body_ang_vel_w"])
    return out


def random_drift(n: int, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Headings (N,) rad anywhere in (-10, 10) and shifts (N, 3) of a few metres."""
    return torch.rand(n, generator=g, dtype=F64) * 20 - 10, torch.randn(
        n, 3, generator=g, dtype=F64
    ) * 3


def test_yaw_align_invariant_to_world_yaw_and_shift():
    g = gen(4)
    w = random_world(g)
    n = w["root_pos_w"].shape[0]
    moved = move_world(w, *random_drift(n, g))
    p, q = yaw_align(w["root_pos_w"], w["root_quat_w"], w["body_pos_w"], w["body_quat_w"])
    p2, q2 = yaw_align(
        moved["root_pos_w"], moved["root_quat_w"], moved["body_pos_w"], moved["body_quat_w"]
    )
    torch.testing.assert_close(p2, p)
    assert same_rotation(q2, q)
    torch.testing.assert_close(
        to_yaw_frame(moved["root_quat_w"], moved["body_lin_vel_w"]),
        to_yaw_frame(w["root_quat_w"], w["body_lin_vel_w"]),
    )
    # the root itself keeps pitch and roll only: R_tilde_B = Ry(theta) Rx(phi), zero yaw
    _, q_root = yaw_align(
        w["root_pos_w"], w["root_quat_w"], w["root_pos_w"][:, None], w["root_quat_w"][:, None]
    )
    torch.testing.assert_close(
        yaw_from_quat(q_root[:, 0]), torch.zeros(n, dtype=F64), atol=1e-9, rtol=0
    )
    torch.testing.assert_close(projected_gravity(q_root[:, 0]), projected_gravity(w["root_quat_w"]))
    # (N, 3) vectors as well as (N, B, 3)
    v = torch.randn(n, 3, generator=g, dtype=F64)
    torch.testing.assert_close(
        to_yaw_frame(w["root_quat_w"], v), to_yaw_frame(w["root_quat_w"], v[:, None])[:, 0]
    )


# ---------------------------------------------------------------- termination (paper Eqs. (1)-(3))


def root_inputs(n: int, dz: float = 0.0, angle: float = 0.0) -> dict[str, torch.Tensor]:
    ref_q = quat_axis(2, torch.full((n,), 0.3)).float()
    return {
        "ref_root_z": torch.full((n,), 0.76),
        "root_z": torch.full((n,), 0.76 - dz),
        "ref_root_quat": ref_q,
        "root_quat": quat_mul(ref_q, quat_axis(0, torch.full((n,), angle)).float()),
    }


def test_pt_survival_is_geometric():
    cfg = TerminationCfg()
    n = 20000
    inputs = root_inputs(n, dz=0.5)  # above theta_pos for every env
    g = gen(5)
    steps = torch.zeros(n, dtype=torch.long)
    alive = torch.ones(n, dtype=torch.bool)
    k = 0
    while alive.any() and k < 20000:
        k += 1
        ids = alive.nonzero()[:, 0]  # only the envs still running, as in a real rollout
        # every env has the same state, so the first len(ids) rows serve (a view, no gather)
        out = probabilistic_termination(
            cfg, **{key: v[: len(ids)] for key, v in inputs.items()}, generator=g
        )
        assert out.unstable.all()
        done = ids[out.terminated]
        steps[done] = k
        alive[done] = False
    assert not alive.any()
    p = cfg.p_term
    # T ~ Geo(p) on {1, 2, ...}: mean 1/p = 200 (paper Eq. (3)), std sqrt(1-p)/p
    sigma_mean = math.sqrt(1 - p) / p / math.sqrt(n)
    assert abs(steps.double().mean().item() - 1 / p) < 5 * sigma_mean
    for kk in (50, 200, 600):
        survival = (steps > kk).double().mean().item()
        expected = (1 - p) ** kk  # P(T > k) = (1 - p_term)^k
        assert abs(survival - expected) < 5 * math.sqrt(expected * (1 - expected) / n)


def test_pt_thresholds_and_errors():
    cfg = TerminationCfg()
    g = gen(6)
    # below both thresholds: never terminates, over many steps
    for _ in range(300):
        out = probabilistic_termination(cfg, **root_inputs(1000, dz=0.24, angle=1.5), generator=g)
        assert not out.unstable.any() and not out.terminated.any()
    torch.testing.assert_close(out.err_z, torch.full((1000,), 0.24), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.err_quat, torch.full((1000,), 1.5), atol=1e-5, rtol=0)
    # either condition alone is unstable; the height condition uses |e_z| (robot too high)
    assert probabilistic_termination(cfg, **root_inputs(10, angle=1.6)).unstable.all()
    assert probabilistic_termination(cfg, **root_inputs(10, dz=-0.3)).unstable.all()


def test_pt_orientation_error_ignores_heading_and_catches_tilt():
    """Tilt reading (default): a robot tracking perfectly but facing 120 degrees away is never
    unstable, even with p_term = 1; a 100-degree tilt is, whatever the headings. The paper's
    literal full-rotation reading flags the heading offset."""
    g = gen(9)
    n = 500
    ref_q = quat_mul(
        quat_from_yaw(torch.rand(n, generator=g, dtype=F64) * 6.3),
        quat_axis(0, 0.3 * torch.randn(n, generator=g, dtype=F64)),
    )  # tilted, any heading
    turned = quat_mul(quat_from_yaw(torch.full((n,), math.radians(120.0), dtype=F64)), ref_q)
    z = torch.full((n,), 0.76, dtype=F64)
    cfg = TerminationCfg(p_term=1.0)
    for _ in range(20):
        out = probabilistic_termination(cfg, z, z, ref_q, turned, generator=g)
        assert not out.unstable.any() and not out.terminated.any()
    assert float(out.err_quat.max()) < 1e-6
    full = probabilistic_termination(TerminationCfg(orientation_error="full"), z, z, ref_q, turned)
    assert full.unstable.all()
    torch.testing.assert_close(full.err_quat, torch.full((n,), math.radians(120.0), dtype=F64))
    # 100 degrees of tilt about a random horizontal axis, plus any heading change
    axis_angle = torch.rand(n, generator=g, dtype=F64) * 6.3
    tilt = torch.zeros(n, 4, dtype=F64)
    half = math.radians(100.0) / 2
    tilt[:, 0], tilt[:, 1], tilt[:, 2] = (
        math.cos(half),
        math.sin(half) * torch.cos(axis_angle),
        math.sin(half) * torch.sin(axis_angle),
    )
    upright = quat_from_yaw(torch.rand(n, generator=g, dtype=F64) * 6.3)
    fallen = quat_mul(quat_from_yaw(torch.rand(n, generator=g, dtype=F64) * 6.3), tilt)
    out = probabilistic_termination(cfg, z, z, upright, fallen)
    assert out.unstable.all() and out.terminated.all()
    torch.testing.assert_close(out.err_quat, torch.full((n,), math.radians(100.0), dtype=F64))
    with pytest.raises(ValueError, match="orientation_error"):
        probabilistic_termination(TerminationCfg(orientation_error="yaw"), z, z, upright, fallen)


def test_hard_termination_is_immediate():
    cfg = TerminationCfg(probabilistic=False)
    inputs = root_inputs(8, dz=0.5)
    inputs["root_z"][:3] = 0.76  # three envs stable
    out = probabilistic_termination(cfg, **inputs)
    assert torch.equal(out.terminated, out.unstable)
    assert out.terminated.tolist() == [False] * 3 + [True] * 5


def test_pt_reproducible_with_seed():
    cfg = TerminationCfg(p_term=0.3)
    inputs = root_inputs(5000, dz=0.5)
    a = probabilistic_termination(cfg, **inputs, generator=gen(7)).terminated
    b = probabilistic_termination(cfg, **inputs, generator=gen(7)).terminated
    c = probabilistic_termination(cfg, **inputs, generator=gen(8)).terminated
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert abs(a.float().mean().item() - 0.3) < 0.05


def test_hard_warmup_then_pt():
    cfg = TerminationCfg(hard_warmup_iterations=3)
    assert [termination_at(cfg, it).probabilistic for it in range(5)] == [
        False,
        False,
        False,
        True,
        True,
    ]
    inputs = root_inputs(100, dz=0.5)  # all unstable: hard termination ends every episode at once
    assert probabilistic_termination(termination_at(cfg, 0), **inputs).terminated.all()
    assert termination_at(TerminationCfg(), 0) == TerminationCfg()  # the paper: PT from the start
    assert not termination_at(
        TerminationCfg(probabilistic=False, hard_warmup_iterations=3), 9
    ).probabilistic


# ---------------------------------------------------------------- adaptive sampling (Eqs. (4)-(6))


def reference_increments(num_frames, cfg, t0, length, err, reached):
    """Per-episode loop straight from paper Eqs. (5)-(6): the sum of increments per frame."""
    delta = torch.zeros(num_frames, dtype=F64)
    for s, T, e, r in zip(t0.tolist(), length.tolist(), err.tolist(), reached.tolist()):
        for t in range(s, s + T):
            if e >= cfg.theta_success:
                d = cfg.dw_inc
            elif r:  # Phi_att
                d = -2 * cfg.dw_dec if t < s + T // 2 else -cfg.dw_dec
            elif t < s + T // 3:  # Phi_dist
                d = -2 * cfg.dw_dec
            elif t < s + T // 2:
                d = -cfg.dw_dec
            elif t < s + (2 * T) // 3:
                d = 0.0
            else:
                d = cfg.dw_inc
            delta[t] += d
    return delta


def test_adps_paper_increments_exact():
    cfg = AdaptiveSamplingCfg(t_max=12)
    s = AdaptiveSampler(60, cfg)
    s.weights.fill_(0.5)
    t0 = torch.tensor([2, 10, 30, 45])
    length = torch.tensor([5, 12, 11, 7])
    err = torch.tensor([0.10, 0.01, 0.01, 0.0599])
    reached = torch.tensor([False, True, False, False])
    s.update(t0, length, err, reached)
    expected = torch.full((60,), 0.5)
    expected[2:7] += 0.10  # e_bar >= theta_success: +dw_i on [t0, t0+T-1]
    expected[10:16] -= 0.10  # Phi_att, T = T_max = 12: floor(T/2) = 6 frames of -2 dw_d ...
    expected[16:22] -= 0.05  # ... then -dw_d
    # Phi_dist, T = 11: floor(T/3) = 3, floor(T/2) = 5, floor(2T/3) = 7
    expected[30:33] -= 0.10
    expected[33:35] -= 0.05
    expected[37:41] += 0.10
    # Phi_dist, T = 7: boundaries 2, 3, 4
    expected[45:47] -= 0.10
    expected[47] -= 0.05
    expected[49:52] += 0.10
    torch.testing.assert_close(s.weights, expected)
    torch.testing.assert_close(
        s.weights.double(),
        0.5 + reference_increments(60, cfg, t0, length, err, reached),
        atol=1e-6,
        rtol=0,
    )


def test_adps_clip_end_is_phi_att_and_clipping():
    cfg = AdaptiveSamplingCfg(t_max=1000)
    s = AdaptiveSampler(30, cfg)
    # init 1.0 = w_max: a failed episode cannot raise further
    s.update(torch.tensor([0]), torch.tensor([10]), torch.tensor([0.5]), torch.tensor([False]))
    assert torch.all(s.weights == 1.0)
    # cut by the clip end at T = 10 < T_max with low error: reached_tmax=True gives Phi_att
    s.update(torch.tensor([0]), torch.tensor([10]), torch.tensor([0.0]), torch.tensor([True]))
    torch.testing.assert_close(s.weights[:10], torch.tensor([0.9] * 5 + [0.95] * 5))
    for _ in range(30):
        s.update(torch.tensor([0]), torch.tensor([10]), torch.tensor([0.0]), torch.tensor([True]))
    torch.testing.assert_close(s.weights[:10], torch.full((10,), cfg.w_min))
    assert torch.all(s.weights[10:] == 1.0)  # frames outside the episodes unchanged
    # p_t = max(w_t, w_min) / sum_j max(w_j, w_min)
    p = s.probabilities()
    torch.testing.assert_close(p, s.weights / s.weights.sum())
    torch.testing.assert_close(p.sum(), torch.tensor(1.0))
    torch.testing.assert_close(p[0] / p[20], torch.tensor(cfg.w_min))


def test_adps_batched_update_equals_sum_then_clip():
    cfg = AdaptiveSamplingCfg(t_max=50)
    g = gen(9)
    n_frames, e = 600, 400
    init = torch.rand(n_frames, generator=g) * 0.9 + 0.05
    t0 = torch.randint(0, n_frames // 2, (e,), generator=g)  # frames >= 350 stay untouched
    length = torch.randint(1, 51, (e,), generator=g)
    err = torch.rand(e, generator=g) * 0.12
    reached = (length == 50) | (torch.rand(e, generator=g) < 0.2)
    s = AdaptiveSampler(n_frames, cfg)
    s.weights.copy_(init)
    s.update(t0, length, err, reached)
    delta = reference_increments(n_frames, cfg, t0, length, err, reached)
    expected = (init.double() + delta).clamp(cfg.w_min, cfg.w_max)
    torch.testing.assert_close(s.weights.double(), expected, atol=1e-5, rtol=0)
    covered = torch.zeros(n_frames, dtype=torch.bool)
    for s0, T in zip(t0.tolist(), length.tolist()):
        covered[s0 : s0 + T] = True
    untouched = ~covered
    assert untouched.any()
    assert torch.equal(s.weights[untouched], init[untouched].clamp(cfg.w_min, cfg.w_max))

    # with no bound hit, one batched call equals calling once per episode (order-free)
    t0, length = torch.tensor([5, 8, 12]), torch.tensor([20, 9, 30])
    err, reached = torch.tensor([0.1, 0.01, 0.02]), torch.tensor([False, False, True])
    a, b = AdaptiveSampler(60, cfg), AdaptiveSampler(60, cfg)
    a.weights.fill_(0.5)
    b.weights.fill_(0.5)
    a.update(t0, length, err, reached)
    for i in (2, 0, 1):
        b.update(t0[i : i + 1], length[i : i + 1], err[i : i + 1], reached[i : i + 1])
    torch.testing.assert_close(a.weights, b.weights)


def test_adps_rejects_bad_episodes():
    s = AdaptiveSampler(20, AdaptiveSamplingCfg(t_max=10))
    ok = {"mean_err": torch.tensor([0.0]), "reached_tmax": torch.tensor([False])}
    for t0, T in ((15, 6), (0, 0), (0, 11), (-1, 3)):
        with pytest.raises(ValueError):
            s.update(torch.tensor([t0]), torch.tensor([T]), **ok)
    empty = torch.tensor([], dtype=torch.long)
    s.update(empty, empty, torch.tensor([]), torch.tensor([], dtype=torch.bool))
    assert torch.all(s.weights == 1.0)


def test_adps_sampling_follows_p_and_skips_invalid_starts():
    n = 12
    valid = torch.ones(n, dtype=torch.bool)
    valid[[5, 11]] = False  # e.g. the last frame of each of two clips
    s = AdaptiveSampler(n, AdaptiveSamplingCfg(), valid_start_mask=valid)
    s.weights.copy_(torch.tensor([1.0, 0.5, 0.05, 0.2, 0.8, 1.0, 0.3, 0.01, 0.6, 0.9, 0.1, 1.0]))
    p = s.probabilities()
    assert p[5] == 0 and p[11] == 0
    torch.testing.assert_close(p[7] / p[2], torch.tensor(1.0))  # max(w, w_min): 0.01 counts as 0.05
    draws = 200000
    counts = torch.bincount(s.sample(draws, generator=gen(10)), minlength=n).double()
    assert counts[5] == 0 and counts[11] == 0
    expected = p.double()[valid] * draws
    chi2 = ((counts[valid] - expected) ** 2 / expected).sum().item()
    assert chi2 < 40.0  # 9 degrees of freedom: P(chi2 > 40) < 1e-5
    assert torch.equal(s.sample(100, generator=gen(3)), s.sample(100, generator=gen(3)))


def test_adps_disabled_is_uniform_and_frozen():
    valid = torch.tensor([True, True, False, True])
    s = AdaptiveSampler(4, AdaptiveSamplingCfg(enabled=False), valid_start_mask=valid)
    s.weights.copy_(torch.tensor([0.1, 1.0, 0.5, 0.2]))
    torch.testing.assert_close(s.probabilities(), torch.tensor([1 / 3, 1 / 3, 0.0, 1 / 3]))
    s.update(torch.tensor([0]), torch.tensor([3]), torch.tensor([0.5]), torch.tensor([False]))
    torch.testing.assert_close(s.weights, torch.tensor([0.1, 1.0, 0.5, 0.2]))
    assert s.entropy() == pytest.approx(1.0)


def test_adps_entropy_segments_state_dict():
    s = AdaptiveSampler(100)
    assert s.entropy() == pytest.approx(1.0)
    s.weights[:] = 0.05
    s.weights[60:70] = 1.0
    s.weights[95:] = 0.9
    assert s.entropy() < 0.9
    starts, means = s.hardest_segments(k=3, seg_len=10)
    assert starts.tolist()[:2] == [60, 90]
    torch.testing.assert_close(means[:2], torch.tensor([1.0, (5 * 0.05 + 5 * 0.9) / 10]))
    starts, _ = s.hardest_segments(k=50, seg_len=30)  # 4 windows, the last one 10 frames long
    assert sorted(starts.tolist()) == [0, 30, 60, 90]
    other = AdaptiveSampler(100)
    other.load_state_dict(s.state_dict())
    assert torch.equal(other.weights, s.weights)
    torch.testing.assert_close(other.probabilities(), s.probabilities())
    with pytest.raises(ValueError):
        AdaptiveSampler(50).load_state_dict(s.state_dict())


def test_episode_error_tracker_mean_eq4():
    tr = EpisodeErrorTracker(3)
    for e in ([0.1, 1.0, 0.0], [0.3, 2.0, 0.0], [0.2, 3.0, 0.0]):
        tr.add(torch.tensor(e))
    torch.testing.assert_close(tr.finish(torch.tensor([0, 1])), torch.tensor([0.2, 2.0]))
    tr.add(torch.tensor([0.5, 0.7, 0.9]))
    torch.testing.assert_close(
        tr.finish(torch.tensor([0, 1, 2])), torch.tensor([0.5, 0.7, 0.9 / 4])
    )


def test_keypoint_error_value_and_invariance():
    robot = torch.zeros(2, 3, 3)
    ref = torch.zeros(2, 3, 3)
    robot[0, 0] = torch.tensor([0.3, 0.4, 0.0])  # 0.5 m on one of three bodies
    robot[1, :, 2] = 0.06
    torch.testing.assert_close(keypoint_error(robot, ref), torch.tensor([0.5 / 3, 0.06]))
    g = gen(11)
    w_robot, w_ref = random_world(g), random_world(g)
    n = w_robot["root_pos_w"].shape[0]

    def e_kp(wr, wf):
        pr, _ = yaw_align(wr["root_pos_w"], wr["root_quat_w"], wr["body_pos_w"], wr["body_quat_w"])
        pf, _ = yaw_align(wf["root_pos_w"], wf["root_quat_w"], wf["body_pos_w"], wf["body_quat_w"])
        return keypoint_error(pr, pf)

    # robot and reference drifted independently in heading and position
    moved_robot = move_world(w_robot, *random_drift(n, g))
    moved_ref = move_world(w_ref, *random_drift(n, g))
    torch.testing.assert_close(e_kp(moved_robot, moved_ref), e_kp(w_robot, w_ref))


# ---------------------------------------------------------------- rewards (paper reward table)


def states(world: dict[str, torch.Tensor]) -> TrackingState:
    return TrackingState.from_world(**world)


def no_action_or_contacts(n: int, dtype=F64):
    zeros = torch.zeros(n, 29, dtype=dtype)
    return zeros, zeros.clone(), torch.zeros(n, 4, 3, dtype=dtype)


TRACKING = ("joint_pos", "joint_vel", "body_lin_vel", "body_ang_vel", "body_pos_rel")


@pytest.mark.parametrize("scale_by_dt", [False, True])
def test_rewards_at_reference_equal_weights(scale_by_dt):
    cfg = RewardCfg(scale_by_dt=scale_by_dt)
    w = random_world(gen(12))
    n = w["root_pos_w"].shape[0]
    # the reference is the robot seen from another heading and place: still a perfect match
    ref = move_world(w, torch.full((n,), 2.0, dtype=F64), torch.ones(n, 3, dtype=F64))
    r = compute_rewards(cfg, RewardInputs(states(w), states(ref), *no_action_or_contacts(n)))
    scale = cfg.dt if scale_by_dt else 1.0
    for name in TRACKING:
        torch.testing.assert_close(
            r[name], torch.full((n,), getattr(cfg, name).weight * scale, dtype=F64)
        )
    assert torch.all(r["action_rate"] == 0) and torch.all(r["undesired_contacts"] == 0)
    torch.testing.assert_close(r["total"], torch.full((n,), 3.5 * scale, dtype=F64))


def test_rewards_known_error_exact_values():
    cfg = RewardCfg(scale_by_dt=False)
    z = lambda *s: torch.zeros(1, *s, dtype=F64)  # noqa: E731
    ref = TrackingState(z(29), z(29), z(2, 3), z(2, 4), z(2, 3), z(2, 3))
    robot = TrackingState(z(29), z(29), z(2, 3), z(2, 4), z(2, 3), z(2, 3))
    robot.joint_pos[0, :2] = 0.1  # mean over 29 joints: 0.02 / 29
    robot.joint_vel[0, 3] = 1.0  # 1 / 29
    robot.body_lin_vel[0, 0, 0] = 0.5  # mean over 2 bodies: 0.125
    robot.body_ang_vel[0, 1, :2] = torch.tensor([0.6, 0.8], dtype=F64)  # mean: 0.5
    robot.body_pos[0, 0, 1] = 0.1  # mean: 0.005
    action, prev = z(29), z(29)
    action[0, :2] = torch.tensor([1.0, 2.0], dtype=F64)  # ||a_t - a_{t-1}||^2 = 5
    forces = torch.tensor(
        [[[0.5, 0, 0], [0, 2.0, 0], [0, 0, 1.0], [3.0, 4.0, 0]]], dtype=F64
    )  # 2 above 1 N
    r = compute_rewards(cfg, RewardInputs(robot, ref, action, prev, forces))
    expected = {
        "joint_pos": math.exp(-0.02 / 29 / 0.1),
        "joint_vel": 0.5 * math.exp(-1.0 / 29 / 5),
        "body_lin_vel": 0.5 * math.exp(-0.125 / 0.25),
        "body_ang_vel": 0.5 * math.exp(-0.5 / 0.5),
        "body_pos_rel": math.exp(-0.005 / 0.01),
        "action_rate": -0.01 * 5,
        "undesired_contacts": -1.0 * 2,
    }
    for name, value in expected.items():
        assert r[name].item() == pytest.approx(value, rel=1e-12), name
    assert r["total"].item() == pytest.approx(sum(expected.values()), rel=1e-12)
    r_dt = compute_rewards(RewardCfg(), RewardInputs(robot, ref, action, prev, forces))
    assert r_dt["total"].item() == pytest.approx(0.02 * sum(expected.values()), rel=1e-12)
    # the literal reading: squared errors summed over joints
    inputs = RewardInputs(robot, ref, action, prev, forces)
    r_sum = compute_rewards(RewardCfg(scale_by_dt=False, joint_error="sum"), inputs)
    assert r_sum["joint_pos"].item() == pytest.approx(math.exp(-0.02 / 0.1), rel=1e-12)
    assert r_sum["joint_vel"].item() == pytest.approx(0.5 * math.exp(-1.0 / 5), rel=1e-12)
    with pytest.raises(ValueError, match="joint_error"):
        compute_rewards(
            RewardCfg(joint_error="max"), RewardInputs(robot, ref, action, prev, forces)
        )


def test_rewards_invariant_to_drift():
    cfg = RewardCfg()
    g = gen(13)
    w_robot = random_world(g)
    # a reference close to the robot (same root, small body and joint errors), so that every
    # tracking term lies well inside (0, weight dt) and the comparison below is not 0 == 0
    noise = {
        "body_pos_w": 0.03,
        "body_lin_vel_w": 0.2,
        "body_ang_vel_w": 0.3,
        "joint_pos": 0.03,
        "joint_vel": 0.2,
    }
    w_ref = dict(w_robot)
    for key, scale in noise.items():
        w_ref[key] = w_robot[key] + scale * torch.randn(w_robot[key].shape, generator=g, dtype=F64)
    n = w_robot["root_pos_w"].shape[0]
    action, prev = (
        torch.randn(n, 29, generator=g, dtype=F64),
        torch.randn(n, 29, generator=g, dtype=F64),
    )
    forces = torch.randn(n, 4, 3, generator=g, dtype=F64)

    def rewards(robot, ref):
        return compute_rewards(cfg, RewardInputs(states(robot), states(ref), action, prev, forces))

    base = rewards(w_robot, w_ref)

    # the same world motion for both, then independent drifts of robot and reference
    alpha, shift = random_drift(n, g)
    common = rewards(move_world(w_robot, alpha, shift), move_world(w_ref, alpha, shift))
    drift = rewards(
        move_world(w_robot, *random_drift(n, g)), move_world(w_ref, *random_drift(n, g))
    )
    for name in base:
        torch.testing.assert_close(common[name], base[name])
        torch.testing.assert_close(drift[name], base[name])
    for name in TRACKING:
        assert torch.all(base[name] > 0.05 * cfg.dt) and torch.all(
            base[name] < getattr(cfg, name).weight * cfg.dt
        )


def test_reward_terms_are_the_table_rows_and_configurable():
    from stubborn.trainer.config import TrainCfg, apply_overrides
    from stubborn.trainer.env.rewards import reward_terms

    names = [name for name, _, _ in reward_terms(RewardCfg())]
    assert names == [*TRACKING, "action_rate", "undesired_contacts"]
    assert [t.weight for _, _, t in reward_terms(RewardCfg())] == [
        1.0,
        0.5,
        0.5,
        0.5,
        1.0,
        -0.01,
        -1.0,
    ]
    cfg = apply_overrides(
        TrainCfg(), ["env.rewards.joint_pos.weight=2.0", "env.rewards.body_pos_rel.param=0.04"]
    )
    w = random_world(gen(14))
    n = w["root_pos_w"].shape[0]
    ref = dict(w, joint_pos=w["joint_pos"] + 0.1)
    inputs = RewardInputs(states(w), states(ref), *no_action_or_contacts(n))
    base, changed = compute_rewards(RewardCfg(), inputs), compute_rewards(cfg.env.rewards, inputs)
    torch.testing.assert_close(changed["joint_pos"], 2.0 * base["joint_pos"])
    assert (
        cfg.env.rewards.body_pos_rel.param == 0.04
        and cfg.env.rewards.contact_force_threshold == 1.0
    )
