"""The MuJoCo Warp backend against the MuJoCo CPU backend, and `stubborn train --backend warp`.

Runs on Warp's CPU device unless STUBBORN_WARP_DEVICE names another (``cuda:0`` in
benchmarks/gpu_check.sh). Warp compiles its kernels on the first step of a cold cache (cached
in ~/.cache/warp or $WARP_CACHE_PATH after), so the backends are built once per module.
"""

from __future__ import annotations

import math
import os

import pytest
import torch
from typer.testing import CliRunner

pytest.importorskip("mujoco_warp", reason="MuJoCo Warp is the optional gpu extra")

from stubborn.cli.main import app
from stubborn.motionlib.robot import load_robot_config
from stubborn.trainer.physics import MujocoCpuBackend, PhysicsParams
from stubborn.trainer.physics.warp import _BATCHED_FIELDS, MujocoWarpBackend
from tests.fixtures.libraries import write_library
from tests.fixtures.training import tiny_train_args

ROBOT = load_robot_config()
DEVICE = os.environ.get("STUBBORN_WARP_DEVICE", "cpu")
N = 4
STEPS = 50
FIELDS = (
    "qpos",
    "qvel",
    "body_pos_w",
    "body_quat_w",
    "body_lin_vel_w",
    "body_ang_vel_w",
    "contact_forces",
)
# Largest error of one policy step (4 substeps) from the same state, nominal model; measured on
# Warp's CPU device (float32) vs MuJoCo C (float64), in parentheses, over 50 steps in which three
# of the four robots fall and one stays up: qpos (4.6e-4), qvel (9.4e-3), body pos (2.8e-5 m),
# quat (2.4e-4), lin vel (7.1e-4 m/s), ang vel (9.6e-3 rad/s), contact force (1.4 N of ~300 N).
TOLERANCE = {
    "qpos": 5e-3,
    "qvel": 0.1,
    "body_pos_w": 1e-3,
    "body_quat_w": 3e-3,
    "body_lin_vel_w": 1e-2,
    "body_ang_vel_w": 0.1,
    "contact_forces": 10.0,
}


@pytest.fixture(scope="module")
def backends():
    warp = MujocoWarpBackend(ROBOT, N, ROBOT.tracked_bodies, device=DEVICE)
    cpu = MujocoCpuBackend(ROBOT, N, ROBOT.tracked_bodies, nthread=1)
    return cpu, warp


def start_state() -> tuple[torch.Tensor, torch.Tensor]:
    """Default pose at standing height, drifting sideways at different speeds and turning."""
    J = ROBOT.num_joints
    qpos = torch.zeros(N, 7 + J)
    qpos[:, 0] = torch.arange(N, dtype=torch.float32)
    qpos[:, 2] = ROBOT.default_root_height
    qpos[:, 3] = 1.0
    qpos[:, 7:] = torch.as_tensor(ROBOT.default_joint_pos)
    qvel = torch.zeros(N, 6 + J)
    qvel[:, 0] = torch.linspace(-0.5, 0.5, N)
    qvel[:, 5] = 0.3
    return qpos, qvel


def targets(k: int) -> torch.Tensor:
    """(N, 4, J) joint targets of policy step k: the default pose plus a 1 Hz swing per substep."""
    J = ROBOT.num_joints
    t = k * ROBOT.policy_dt + torch.arange(4) * ROBOT.sim_dt
    swing = 0.3 * torch.sin(2 * math.pi * t)[:, None] * torch.linspace(-1.0, 1.0, J)
    return (
        (torch.as_tensor(ROBOT.default_joint_pos, dtype=torch.float32) + swing)
        .expand(N, 4, J)
        .contiguous()
    )


def step_errors(cpu, warp, steps: int) -> dict[str, torch.Tensor]:
    """(steps, N) largest error per field of each policy step, both started from the CPU state."""
    ids = torch.arange(N)
    qpos, qvel = start_state()
    cpu.set_state(ids, qpos, qvel)
    errors = {f: [] for f in FIELDS}
    for k in range(steps):
        q, v = cpu.qpos.clone(), cpu.qvel.clone()
        cpu.set_state(ids, q, v)
        warp.set_state(ids, q, v)
        for f in FIELDS[2:6]:  # same state: same kinematics
            assert torch.allclose(getattr(warp, f).cpu(), getattr(cpu, f), atol=1e-5), f
        cpu.step(targets(k))
        warp.step(targets(k).to(warp.device))
        assert not warp.diverged.any()
        for f in FIELDS:
            diff = (getattr(warp, f).cpu() - getattr(cpu, f)).abs()
            errors[f].append(diff.reshape(N, -1).amax(dim=1))
    return {f: torch.stack(e) for f, e in errors.items()}


def test_warp_steps_like_mujoco_cpu_from_the_same_states(backends):
    cpu, warp = backends
    assert warp.contact_body_names == cpu.contact_body_names and warp.link_names == cpu.link_names
    assert torch.equal(warp.joint_limits.cpu(), cpu.joint_limits)
    errors = step_errors(cpu, warp, STEPS)
    worst = {f: float(e.max()) for f, e in errors.items()}
    print("warp vs cpu, largest one-step error:", {f: f"{v:.2g}" for f, v in worst.items()})
    for f, tol in TOLERANCE.items():
        assert worst[f] < tol, (f, worst[f], tol)
    assert float(cpu.contact_forces.norm(dim=-1).sum()) > 100.0  # the steps covered floor contacts


def test_randomized_params_match_mj_setconst_and_divergence_rolls_back(backends):
    """Domain randomization gives MuJoCo's derived constants; an exploding world is rolled back
    and flagged, the others step on."""
    cpu, warp = backends
    J, L = ROBOT.num_joints, len(cpu.link_names)
    g = torch.Generator().manual_seed(0)

    def u(lo, hi, *s):
        return lo + (hi - lo) * torch.rand(*s, generator=g)

    def draw(n):
        return PhysicsParams(
            friction=u(0.6, 1.0, n),
            kp_scale=u(0.8, 1.2, n, J),
            kd_scale=u(0.8, 1.2, n, J),
            armature_scale=u(0.8, 1.2, n, J),
            link_mass_scale=u(0.8, 1.2, n, L),
            base_mass_add=u(-5.0, 5.0, n),
            base_com_add=u(-0.05, 0.05, n, 3),
        )

    ids = torch.arange(N)
    try:
        # set_const runs eagerly, is captured, then replayed from its graph: all three must match.
        for env_ids in (ids, ids, torch.tensor([1, 3])):
            params = draw(len(env_ids))
            cpu.set_params(env_ids, params)
            warp.set_params(env_ids, params)
            for name in _BATCHED_FIELDS:
                expected = torch.stack(
                    [torch.as_tensor(getattr(m, name), dtype=torch.float32) for m in cpu.models]
                )
                got = warp._fields[name].cpu().reshape(expected.shape)
                assert torch.allclose(got, expected, rtol=1e-4, atol=1e-6), name

        qpos, qvel = start_state()
        qvel[1, 6:] = 1e5  # beyond max_qvel after any step: diverged
        warp.set_state(ids, qpos, qvel)
        warp.step(targets(0).to(warp.device))
        assert warp.diverged.cpu().tolist() == [False, True, False, False]
        assert torch.equal(warp.qpos[1].cpu(), qpos[1]) and torch.equal(warp.qvel[1].cpu(), qvel[1])
        assert torch.isfinite(warp.body_pos_w).all() and torch.isfinite(warp.contact_forces).all()
        assert not torch.equal(warp.qpos[0].cpu(), qpos[0])
        warp.set_state(ids[1:2], qpos[:1], torch.zeros(1, 6 + J))
        assert not warp.diverged.any()
    finally:
        nominal = PhysicsParams.nominal(N, J, L)
        cpu.set_params(ids, nominal)
        warp.set_params(ids, nominal)


def test_push_adds_world_frame_velocity(backends):
    _, warp = backends
    ids = torch.arange(N)
    qpos, qvel = start_state()
    half = math.sqrt(0.5)
    qpos[2, 3:7] = torch.tensor([half, 0.0, 0.0, half])  # yawed 90 degrees
    warp.set_state(ids, qpos, qvel)
    lin = torch.tensor([[0.1, 0.2, 0.3]])
    ang = torch.tensor([[0.0, 0.5, 0.0]])  # world y = root -x for world 2
    warp.push(torch.tensor([2]), lin, ang)
    v = warp.qvel[2].cpu()
    assert torch.allclose(v[:3], qvel[2, :3] + lin[0], atol=1e-6)
    assert torch.allclose(v[3:6], qvel[2, 3:6] + torch.tensor([0.5, 0.0, 0.0]), atol=1e-6)
    assert torch.equal(warp.qvel[0].cpu(), qvel[0])


def test_cli_trains_two_iterations_with_the_warp_backend(tmp_path):
    lib = write_library(tmp_path / "tiny.h5", [("walk", 30, 0.4), ("sway", 20, 0.0)])
    run = tmp_path / "run"
    args = [*tiny_train_args(lib, run), "--backend", "warp", "--device", DEVICE]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "(warp physics)" in result.output and "it 2/2" in result.output
    assert (run / "model_2.pt").is_file()
