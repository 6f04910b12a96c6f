"""The one G1 model: MuJoCo and Pinocchio agree, the batched FK matches MuJoCo, contacts as documented."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import (
    BatchedFK,
    body_names,
    build_mj_model,
    build_pin_model,
    joint_qpos_indices,
    load_robot_config,
    mj_qpos_to_pin_q,
)


@pytest.fixture(scope="module")
def model():
    return build_mj_model()


def random_qpos(model, n, seed=0):
    rng = np.random.default_rng(seed)
    q = np.zeros((n, model.nq))
    q[:, :3] = rng.normal(size=(n, 3))
    q[:, 3:7] = Q.normalize(rng.normal(size=(n, 4)))
    q[:, 7:] = rng.uniform(model.jnt_range[1:, 0], model.jnt_range[1:, 1], size=(n, model.nq - 7))
    return q


def test_model_structure(model):
    cfg = load_robot_config()
    assert model.nq == 36 and model.nv == 35 and model.nu == 29
    assert model.opt.timestep == pytest.approx(0.005)
    # joint order of qpos is Unitree's order from data/g1.toml
    assert list(joint_qpos_indices(model)) == list(range(7, 36))
    for i, name in enumerate(cfg.joint_names):
        act = model.actuator(name.removesuffix("_joint"))
        assert model.actuator_trnid[act.id, 0] == model.joint(name).id
        assert act.gainprm[0] == pytest.approx(cfg.kp[i])
        assert -act.biasprm[2] == pytest.approx(cfg.kd[i])
        assert act.forcerange[1] == pytest.approx(cfg.effort_limit[i])
        assert model.dof_armature[model.joint(name).dofadr[0]] == pytest.approx(cfg.armature[i])
    assert 33.0 < sum(model.body_mass) < 33.7  # the URDF's total: 33.341 kg
    for site in (
        "left_ankle_roll_link_site",
        "right_ankle_roll_link_site",
        "left_rubber_hand_site",
    ):
        assert model.site(site).id >= 0


def test_mujoco_and_pinocchio_fk_agree(model):
    pm = build_pin_model()
    pd = pm.createData()
    data = mujoco.MjData(model)
    assert pm.nq == 36 and pm.nv == 35
    assert [pm.names[i] for i in range(2, pm.njoints)] == list(load_robot_config().joint_names)
    for q in random_qpos(model, 20):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        pin.framesForwardKinematics(pm, pd, mj_qpos_to_pin_q(q))
        for b, name in enumerate(body_names(model), start=1):
            frame = pd.oMf[pm.getFrameId(name)]
            np.testing.assert_allclose(frame.translation, data.xpos[b], atol=1e-6)
            np.testing.assert_allclose(frame.rotation, data.xmat[b].reshape(3, 3), atol=1e-6)


def test_batched_fk_matches_mujoco_positions_and_velocities(model):
    fk = BatchedFK(model)
    q = random_qpos(model, 8, seed=1)
    qvel = np.random.default_rng(2).normal(size=(8, model.nv))
    ang_w = Q.rotate(q[:, 3:7], qvel[:, 3:6])  # MuJoCo's free-joint angular velocity is local
    pos, quat, lin, ang = fk.with_velocities(
        q[:, :3], q[:, 3:7], q[:, 7:], qvel[:, :3], ang_w, qvel[:, 6:]
    )
    data = mujoco.MjData(model)
    v = np.zeros(6)
    for t in range(8):
        data.qpos[:], data.qvel[:] = q[t], qvel[t]
        mujoco.mj_forward(model, data)
        np.testing.assert_allclose(pos[t], data.xpos[1:], atol=1e-9)
        np.testing.assert_allclose(Q.canonical(quat[t]), Q.canonical(data.xquat[1:]), atol=1e-9)
        for b in range(1, model.nbody):
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, b, v, 0)
            np.testing.assert_allclose(ang[t, b - 1], v[:3], atol=1e-9)
            np.testing.assert_allclose(lin[t, b - 1], v[3:], atol=1e-9)


def test_batched_fk_of_a_body_subset_is_the_full_fk_on_its_chain(model):
    fk = BatchedFK(model)
    q = random_qpos(model, 6, seed=3)
    full_pos, full_quat = fk(q[:, :3], q[:, 3:7], q[:, 7:])
    foot = model.body("left_ankle_roll_link").id - 1
    chain = fk.chain([foot])
    assert chain[-1] == foot and all(fk.parent[b] in (0, *chain) for b in chain)
    pos, quat = fk(q[:, :3], q[:, 3:7], q[:, 7:], bodies=[foot])
    np.testing.assert_array_equal(pos[:, chain], full_pos[:, chain])
    np.testing.assert_array_equal(quat[:, chain], full_quat[:, chain])
    others = np.setdiff1d(np.arange(1, len(fk.body_names)), chain)
    assert others.size and np.isnan(pos[:, others]).all()


def test_cross_is_numpys():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(5, 2, 3)), rng.normal(size=(2, 3))
    np.testing.assert_array_equal(Q.cross(a, b), np.cross(a, b))


def test_every_link_can_touch_the_floor_and_self_pairs_are_explicit(model):
    floor = model.geom("floor").id
    robot_geoms = [
        g for g in range(model.ngeom) if model.geom_bodyid[g] > 0 and model.geom_conaffinity[g]
    ]
    bodies_with_collision = {model.geom_bodyid[g] for g in robot_geoms}
    for g in robot_geoms:  # robot geom vs floor passes the contype/conaffinity filter
        assert (model.geom_contype[g] & model.geom_conaffinity[floor]) or (
            model.geom_contype[floor] & model.geom_conaffinity[g]
        )
        assert model.geom_contype[g] == 0  # robot-robot contacts only through explicit pairs
    assert len(bodies_with_collision) >= 30
    paired = {
        (model.geom_bodyid[a], model.geom_bodyid[b])
        for a, b in zip(model.pair_geom1, model.pair_geom2)
    }
    knees = (model.body("left_knee_link").id, model.body("right_knee_link").id)
    assert knees in paired or knees[::-1] in paired


def test_fingerprint_is_stable_and_depends_on_config(tmp_path):
    cfg = load_robot_config()
    assert cfg.fingerprint == load_robot_config().fingerprint
    other = tmp_path / "g1.toml"
    from stubborn.motionlib.robot import data_path

    other.write_text(data_path("g1.toml").read_text().replace("kp = 14.25", "kp = 15.0"))
    assert load_robot_config(str(other)).fingerprint != cfg.fingerprint
