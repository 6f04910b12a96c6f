"""Terrain boxes in the physics: a foot on a box top is held there, on the CPU backend and on
MuJoCo Warp (Warp's CPU device unless STUBBORN_WARP_DEVICE names another), and the two agree;
parked boxes touch nothing; the ground height under points reads the placed boxes."""

from __future__ import annotations

import os

import pytest
import torch

from stubborn.motionlib.robot import load_robot_config
from stubborn.trainer.physics import MujocoCpuBackend, PhysicsParams

ROBOT = load_robot_config()
N, P = 3, 2
TOP = 0.3  # m, box top


def standing(height: float) -> tuple[torch.Tensor, torch.Tensor]:
    """N robots in the default pose, feet ``height`` m above the floor (+ a 1 cm drop)."""
    J = ROBOT.num_joints
    qpos = torch.zeros(N, 7 + J)
    qpos[:, 0] = torch.arange(N, dtype=torch.float32) * 3.0  # far apart: each env has its own
    qpos[:, 2] = ROBOT.default_root_height + height + 0.01
    qpos[:, 3] = 1.0
    qpos[:, 7:] = torch.as_tensor(ROBOT.default_joint_pos)
    return qpos, torch.zeros(N, 6 + J)


def boxes() -> tuple[torch.Tensor, torch.Tensor]:
    """Env 0: a 0.3 m box under the robot; env 1: the same box 1 m away; env 2: both parked."""
    lo, hi = torch.zeros(N, P, 3), torch.zeros(N, P, 3)
    for env, dx in ((0, 0.0), (1, 1.0)):
        x = 3.0 * env + dx
        lo[env, 0] = torch.tensor([x - 0.4, -0.4, 0.0])
        hi[env, 0] = torch.tensor([x + 0.4, 0.4, TOP])
    return lo, hi


def settle(backend, steps: int = 50) -> torch.Tensor:
    """Hold the default pose for ``steps`` policy steps; returns the pelvis height (N,) m."""
    J = ROBOT.num_joints
    target = torch.as_tensor(ROBOT.default_joint_pos, dtype=torch.float32).expand(N, 4, J)
    for _ in range(steps):
        backend.step(target.contiguous())
    return backend.qpos[:, 2].clone()


def run(backend) -> tuple[torch.Tensor, torch.Tensor]:
    ids = torch.arange(N)
    lo, hi = boxes()
    backend.set_boxes(ids, lo, hi)
    qpos, qvel = standing(0.0)
    qpos[0, 2] += TOP  # env 0 starts standing on its box
    backend.set_state(ids, qpos, qvel)
    return settle(backend), backend.contact_forces.clone()


@pytest.fixture(scope="module")
def cpu_result():
    return run(MujocoCpuBackend(ROBOT, N, ROBOT.tracked_bodies, nthread=1, num_boxes=P))


def test_foot_on_box_top_is_supported(cpu_result):
    z, contact = cpu_result
    stand = float(z[2])  # env 2: both boxes parked, the robot stands on the floor
    assert stand > 0.6, "the robot on the floor fell"
    assert abs(float(z[0]) - (stand + TOP)) < 0.01, "the robot on the box sank or fell"
    assert abs(float(z[1]) - stand) < 0.01, "a box beside the robot changed its stance"
    # The ground force on the robot standing on the box carries its weight, as the floor's does
    # on the robot beside it: the contact sensors see the boxes, not only the floor.
    on_box, on_floor = float(contact[0, :, 2].sum()), float(contact[2, :, 2].sum())
    assert abs(on_floor) > 250.0
    assert abs(on_box - on_floor) < 0.05 * abs(on_floor)


def test_no_terrain_model_is_unchanged():
    """A backend without terrain boxes has no pool geoms and reads floor-only contact sensors."""
    plain = MujocoCpuBackend(ROBOT, 1, ROBOT.tracked_bodies, nthread=1)
    assert plain.num_boxes == 0 and plain.box_lo_w.shape == (1, 0, 3)
    assert not any(
        plain.model.geom(g).name.startswith("terrain_box_") for g in range(plain.model.ngeom)
    )
    plain.set_boxes(torch.arange(1), torch.zeros(1, 0, 3), torch.zeros(1, 0, 3))  # a no-op
    with pytest.raises(ValueError, match="pool of 0 boxes"):
        plain.set_boxes(torch.arange(1), torch.zeros(1, 1, 3), torch.ones(1, 1, 3))


def test_ground_height_reads_the_placed_boxes():
    be = MujocoCpuBackend(ROBOT, N, ROBOT.tracked_bodies, nthread=1, num_boxes=P)
    lo, hi = boxes()
    be.set_boxes(torch.arange(N), lo, hi)
    xy = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    xy = torch.stack([xy + torch.tensor([3.0 * e, 0.0]) for e in range(N)])  # (N, 3, 2)
    g = be.ground_height(xy)
    assert torch.allclose(g, torch.tensor([[TOP, 0, TOP], [0, TOP, 0], [0, 0, 0]]))


def test_boxes_follow_the_floor_friction():
    be = MujocoCpuBackend(ROBOT, 1, ROBOT.tracked_bodies, nthread=1, num_boxes=P)
    params = PhysicsParams.nominal(1, ROBOT.num_joints, len(be.link_names), friction=0.7)
    be.set_params(torch.arange(1), params)
    pool = [be.model.geom(f"terrain_box_{i}").id for i in range(P)]
    floor = be.model.geom("floor").id
    assert (be.models[0].geom_friction[pool, 0] == be.models[0].geom_friction[floor, 0]).all()
    assert be.models[0].geom_friction[floor, 0] == pytest.approx(0.7)
    lo, hi = boxes()
    be.set_boxes(torch.arange(1), lo[:1], hi[:1], friction=torch.tensor([[0.5, 0.4]]))
    assert be.models[0].geom_friction[pool[0], 0] == pytest.approx(0.5)  # the one placed box


def test_warp_agrees_with_cpu_on_terrain(cpu_result):
    pytest.importorskip("mujoco_warp", reason="MuJoCo Warp is the optional gpu extra")
    from stubborn.trainer.physics.warp import MujocoWarpBackend

    device = os.environ.get("STUBBORN_WARP_DEVICE", "cpu")
    z, contact = run(MujocoWarpBackend(ROBOT, N, ROBOT.tracked_bodies, device=device, num_boxes=P))
    z_cpu, contact_cpu = cpu_result
    assert torch.allclose(z.cpu(), z_cpu, atol=0.01), (z, z_cpu)
    assert abs(float(contact[0, :, 2].sum()) - float(contact_cpu[0, :, 2].sum())) < 60.0


def test_warp_places_boxes_per_world():
    """Placing boxes in one world leaves the others' boxes where they were."""
    pytest.importorskip("mujoco_warp", reason="MuJoCo Warp is the optional gpu extra")
    from stubborn.trainer.physics.warp import MujocoWarpBackend

    device = os.environ.get("STUBBORN_WARP_DEVICE", "cpu")
    be = MujocoWarpBackend(ROBOT, N, ROBOT.tracked_bodies, device=device, num_boxes=P)
    lo, hi = boxes()
    be.set_boxes(torch.arange(N), lo, hi)
    pool = be._boxes
    before = be._fields["geom_pos"][:, pool].clone()
    be.set_boxes(torch.tensor([2]), lo[:1], hi[:1])  # world 2 gets world 0's box
    after = be._fields["geom_pos"][:, pool]
    assert torch.equal(after[:2], before[:2])
    assert torch.allclose(after[2, 0].cpu(), 0.5 * (lo[0, 0] + hi[0, 0]))
    assert torch.allclose(be._geom_xpos[2, pool[0]].cpu(), 0.5 * (lo[0, 0] + hi[0, 0]))
    assert float(after[2, 1, 2]) < -10  # its second box parked
