"""The reference's own floor contacts (trainer/env/ground_contact.py): lowest points of collision
primitives, which G1 bodies a standing and a lying pose rest on the floor, and the undesired-contact
reward term that leaves those out."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.env.ground_contact import body_lowest_z, geom_lowest_z, reference_on_ground
from stubborn.trainer.physics.model import build_training_spec
from tests.fixtures.libraries import ROBOT, write_library
from tests.trainer.env.test_env import quiet_cfg

PRIMITIVES = """
<mujoco><worldbody><body name="b"><freejoint/>
  <geom name="sphere" type="sphere" size="0.05" pos="0.3 0 0"/>
  <geom name="capsule" type="capsule" size="0.04 0.12" pos="0 0.3 0" euler="30 40 0"/>
  <geom name="cylinder" type="cylinder" size="0.06 0.1" pos="0 0 0.3" euler="0 70 20"/>
  <geom name="box" type="box" size="0.05 0.08 0.12" pos="-0.3 0 0" euler="10 20 30"/>
</body></worldbody></mujoco>
"""


def _brute_force_lowest(model, data, g: int) -> float:
    """Lowest z from points of the geom's surface: the box's corners, the capsule's two end
    spheres, the cylinder's two rims (dense), the sphere's centre less its radius."""
    pos, rot, size = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3), model.geom_size[g]
    kind = model.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_SPHERE:
        return pos[2] - size[0]
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        ends = pos + np.outer([-1, 1], rot[:, 2] * size[1])
        return ends[:, 2].min() - size[0]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        return (pos + (signs * size) @ rot.T)[:, 2].min()
    a = np.linspace(0, 2 * np.pi, 20000)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1) * size[0]
    pts = np.concatenate([ring + [0, 0, h] for h in (-size[1], size[1])]) @ rot.T + pos
    return pts[:, 2].min()


def test_lowest_points_of_primitives_match_their_surfaces():
    model = mujoco.MjModel.from_xml_string(PRIMITIVES)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(size=4)
        data.qpos[:] = [*rng.normal(size=3), *(q / np.linalg.norm(q))]
        mujoco.mj_kinematics(model, data)
        geoms = np.arange(model.ngeom)
        low = geom_lowest_z(model, geoms, data.geom_xpos[:, 2], data.geom_xmat[:, 6:9])
        expect = [_brute_force_lowest(model, data, g) for g in geoms]
        np.testing.assert_allclose(low, expect, atol=1e-6)


@pytest.fixture(scope="module")
def g1():
    return build_training_spec(ROBOT).compile()


def _pose(root_z: float, quat=(1.0, 0.0, 0.0, 0.0)) -> np.ndarray:
    return np.concatenate([[0.0, 0.0, root_z], quat, ROBOT.default_joint_pos])


def _on_back(model, depth: float = 0.0) -> np.ndarray:
    """The default pose rotated -90 deg about y (lying on the back), torso sunk ``depth`` m."""
    back = _pose(0.0, (np.sqrt(0.5), 0.0, -np.sqrt(0.5), 0.0))
    back[2] -= body_lowest_z(model, back[None], ["torso_link"])[0, 0] + depth
    return back


def test_standing_rests_the_feet_only_and_lying_on_the_back_rests_the_body(g1):
    bodies = ["left_ankle_roll_link", "left_knee_link", "pelvis_contour_link", "torso_link"]
    bodies += ["left_wrist_yaw_link"]
    stand = _pose(1.0)
    stand[2] -= body_lowest_z(g1, stand[None], ["left_ankle_roll_link"])[0, 0]  # soles at z = 0
    on = reference_on_ground(g1, stand[None], bodies, 0.05)[0]
    assert on.tolist() == [True, False, False, False, False]
    # on the back: pelvis and torso on the floor, the feet and knees up (bent legs)
    back = _on_back(g1)
    on = dict(zip(bodies, reference_on_ground(g1, back[None], bodies, 0.05)[0]))
    assert on["torso_link"] and on["pelvis_contour_link"]
    assert not reference_on_ground(g1, back[None], bodies, 0.0).any()  # 0: the exception is off


def test_contacts_the_reference_makes_are_not_undesired(tmp_path, g1):
    """The robot dropped on its back onto the floor: its body contacts are penalised while the
    reference stands, and not on frames where the reference rests those bodies there too."""
    lib = write_library(tmp_path / "walk.h5", [("walk", 60, 0.4)])
    env = TrackingEnv(quiet_cfg(2), lib, seed=0)
    lying = torch.as_tensor(_on_back(g1, depth=0.005), dtype=torch.float32)
    env.backend.set_state(torch.arange(2), lying.expand(2, -1), torch.zeros(2, 6 + env.num_actions))
    env.backend.step(env.backend.qpos[:, 7:].clone().unsqueeze(1).expand(-1, env.decimation, -1))
    penalty = env.evaluate()[2]["undesired_contacts"]
    assert bool((penalty < 0).all())  # the synthetic walk keeps every body but the feet up
    env.reference_contacts[:] = True  # as if the reference lay there as well
    assert float(env.evaluate()[2]["undesired_contacts"].abs().max()) == 0.0
