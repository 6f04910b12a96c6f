"""The interaction-mesh task (`retarget/ik/mink_mesh.py`) and its human points
(`mapping/targets.py`, `_mesh_points`)."""

from __future__ import annotations

import dataclasses

import mink
import mujoco
import numpy as np
import pytest

from stubborn.motionlib.robot import robot_geometry
from stubborn.retarget.ik import IKParams, MinkIK
from stubborn.retarget.ik.mink_mesh import InteractionMeshTask
from stubborn.retarget.io import to_human_motion
from stubborn.retarget.mapping import build_targets, load_body_map
from stubborn.retarget.mapping.targets import _mesh_points
from tests.fixtures.synthetic_variants import make_varied_clip

BODIES = (
    "pelvis",
    "left_knee_link",
    "right_knee_link",
    "left_elbow_link",
    "left_wrist_yaw_link",
    "right_wrist_yaw_link",
)


def _task(sigma: float = 0.3):
    robot = robot_geometry()
    task = InteractionMeshTask(robot.model, BODIES, sigma)
    rng = np.random.default_rng(0)
    task.set_points(rng.uniform(-0.05, 0.05, (len(BODIES), 3)))
    q = robot.default_qpos.copy()
    q[robot.joint_qpos] = rng.uniform(*robot.joint_range.T) * 0.5
    return task, mink.Configuration(robot.model, q)


def test_the_error_is_blind_to_a_common_translation_and_sees_a_change_of_shape():
    task, conf = _task()
    points = task._robot_points(conf.data)  # (N, 3) m
    task.set_target(points + np.array([0.3, -1.0, 0.2]), np.ones(len(BODIES)))
    np.testing.assert_allclose(task.compute_error(conf), 0.0, atol=1e-12)
    moved = points.copy()
    moved[4] += [0.0, 0.0, 0.1]  # the left hand 10 cm higher in the human
    task.set_target(moved, np.ones(len(BODIES)))
    error = task.compute_error(conf).reshape(-1, 3)  # (N, 3) m
    # the hand's own Laplacian coordinate is off by the most, downwards (robot below the human)
    assert np.argmax(np.linalg.norm(error, axis=1)) == 4 and error[4, 2] < -0.05


def test_the_laplacian_rows_sum_to_zero_and_near_points_weigh_more():
    task, _ = _task()
    human = np.array([[0, 0, 0], [0.1, 0, 0], [1.0, 0, 0], [0, 0.1, 0], [0, 1, 0], [2, 2, 2.0]])
    task.set_target(human, np.ones(6))
    L = task.laplacian
    np.testing.assert_allclose(L.sum(axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.diag(L), 1.0)
    assert -L[0, 1] > 10 * -L[0, 2]  # 0.1 m away against 1 m away, sigma 0.3 m
    # a point far from all others: its row still sums to zero (W row-normalised)
    assert np.isclose(L[5].sum(), 0.0) and np.all(L[5, :5] <= 0.0)


def test_a_point_without_weight_is_in_nobodys_neighbourhood():
    task, conf = _task()
    weight = np.ones(len(BODIES))
    weight[2] = 0.0
    task.set_target(task._robot_points(conf.data), weight)
    np.testing.assert_array_equal(task.laplacian[2], 0.0)
    np.testing.assert_array_equal(task.laplacian[:, 2], 0.0)
    np.testing.assert_array_equal(task.cost.reshape(-1, 3)[2], 0.0)
    np.testing.assert_array_equal(task.compute_jacobian(conf).reshape(len(BODIES), 3, -1)[2], 0.0)


def _finite_difference_jacobian(task, conf, eps: float = 1e-6) -> np.ndarray:
    q0, e0 = conf.q.copy(), task.compute_error(conf)
    numeric = np.empty((len(e0), conf.model.nv))
    for v in range(conf.model.nv):
        dq = np.zeros(conf.model.nv)
        dq[v] = eps
        conf.update(q0)
        conf.integrate_inplace(dq, 1.0)
        numeric[:, v] = (task.compute_error(conf) - e0) / eps
    conf.update(q0)
    return numeric


def test_the_jacobian_is_the_errors_derivative():
    task, conf = _task()
    rng = np.random.default_rng(1)
    task.set_target(task._robot_points(conf.data) + rng.normal(0, 0.05, (6, 3)), np.ones(6))
    jac = task.compute_jacobian(conf)  # (3N, nv)
    np.testing.assert_allclose(jac, _finite_difference_jacobian(task, conf), atol=1e-5)


def test_still_joints_are_not_moved_by_the_mesh_and_its_jacobian_stays_exact():
    task, conf = _task()
    wrists = IKParams().mesh_still_joints
    assert len(wrists) == 6 and all("wrist" in j for j in wrists)
    still = InteractionMeshTask(conf.model, BODIES, 0.3, wrists)
    still.set_points(task.local)
    rng = np.random.default_rng(2)
    human = task._robot_points(conf.data) + rng.normal(0, 0.05, (6, 3))
    for t in (task, still):
        t.set_target(human, np.ones(6))
    full, held = task.compute_jacobian(conf), still.compute_jacobian(conf)
    dofs = [conf.model.joint(j).dofadr[0] for j in wrists]
    assert np.abs(full[:, dofs]).max() > 1e-3  # the hands' points do move with the wrists
    np.testing.assert_allclose(held[:, dofs], 0.0, atol=1e-12)  # the wrist-roll anchors do not
    np.testing.assert_allclose(held, _finite_difference_jacobian(still, conf), atol=1e-5)
    # the hands' points: on the forearm at the wrist roll, the human's at the same fraction of
    # the elbow -> hand segment
    model, d = conf.model, still._zero_pose
    for hand, side in ((4, "left"), (5, "right")):
        assert model.body(int(still.body_ids[hand])).name == f"{side}_wrist_roll_link"

    def point(body: str, local: np.ndarray) -> np.ndarray:
        b = model.body(body).id
        return d.xpos[b] + d.xmat[b].reshape(3, 3) @ local

    elbow = point("left_elbow_link", task.local[3])
    roll = point("left_wrist_roll_link", np.zeros(3))
    hand = point("left_wrist_yaw_link", task.local[4])
    f = np.linalg.norm(roll - elbow) / np.linalg.norm(hand - elbow)
    assert 0.3 < f < 1.0 and still.fraction[4] == pytest.approx(f)
    np.testing.assert_allclose(still.human[4], human[3] + f * (human[4] - human[3]))
    np.testing.assert_array_equal(np.delete(still.human, [4, 5], 0), np.delete(human, [4, 5], 0))


def test_a_point_below_a_still_joint_needs_a_mesh_point_above():
    model = robot_geometry().model
    bodies = ("left_knee_link", "left_wrist_yaw_link")  # nothing of the arm's chain above
    with pytest.raises(ValueError, match="no mesh body is above it"):
        InteractionMeshTask(model, bodies, 0.3, ("left_wrist_roll_joint",))


def test_a_residual_beyond_huber_is_charged_linearly():
    task, conf = _task()
    robust = InteractionMeshTask(conf.model, BODIES, 0.3, huber=0.05)
    robust.set_points(task.local)
    points = robust._robot_points(conf.data)
    human = points.copy()
    human[:, 2] += 0.4  # a common shift: no residual
    human[4] += [0.0, 0.0, 0.3]  # one hand 30 cm higher: a large residual there
    weight = np.full(6, 2.0)
    for t in (task, robust):
        t.set_target(human, weight)
    error = robust.compute_error(conf).reshape(-1, 3)
    norm = np.linalg.norm(error, axis=1)
    assert norm[4] > 0.2 and (norm < 0.05).sum() >= 2  # the hand far beyond, some points within
    plain_jac, plain_err, _ = task.compute_qp_residual(conf)
    jac, err, _ = robust.compute_qp_residual(conf)
    factor = np.sqrt(np.minimum(1.0, 0.05 / norm))  # Huber's reweighting per point
    np.testing.assert_allclose(err.reshape(-1, 3), plain_err.reshape(-1, 3) * factor[:, None])
    np.testing.assert_allclose(
        jac.reshape(6, 3, -1), plain_jac.reshape(6, 3, -1) * factor[:, None, None]
    )
    np.testing.assert_array_equal(robust.cost, np.full(18, 2.0))  # the base cost is kept


def test_sigma_must_be_positive():
    robot = robot_geometry()
    with pytest.raises(ValueError, match="sigma must be > 0"):
        InteractionMeshTask(robot.model, BODIES, 0.0)


def _targets():
    robot = robot_geometry()
    bmap = load_body_map("lafan1")
    human = to_human_motion(make_varied_clip(1.0, 30.0, seed=3), name="short")
    return human, bmap, robot, build_targets(human, bmap, robot)


def test_mesh_points_are_the_uniformly_scaled_human_with_the_feet_at_their_targets():
    human, bmap, robot, targets = _targets()
    mesh = targets.mesh_points  # (T, K, 3) m
    assert mesh.shape == targets.pos.shape
    feet = [k for k, b in enumerate(bmap.bodies) if b.foot]
    # the feet: the target points of the foot bodies (their origin plus the matched point)
    foot_points = targets.pos[:, feet] + _rotate(targets.quat[:, feet], targets.local_points[feet])
    np.testing.assert_allclose(mesh[:, feet], foot_points, atol=1e-9)
    # the rest: the human's joints, every distance scaled by one factor
    rest = [k for k, b in enumerate(bmap.bodies) if not b.foot]
    raw = human.joint_pos_w[:, [human.index(bmap.bodies[k].joint) for k in rest]]
    d_raw = np.linalg.norm(raw[:, :, None] - raw[:, None], axis=-1)
    d_mesh = np.linalg.norm(mesh[:, rest, None] - mesh[:, None, rest], axis=-1)
    off = d_raw > 0.05
    ratio = d_mesh[off] / d_raw[off]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-9)
    assert 0.5 < ratio[0] < 1.0  # the G1 is smaller than the LAFAN1 actor


def test_mesh_points_place_the_root_where_the_per_chain_scaling_does():
    human, bmap, robot, targets = _targets()
    scaled = human.joint_pos_w.copy()  # any scaled skeleton: only its root is used
    scaled[:, :, 0] += 1.0
    feet = targets.mesh_points[:, [k for k, b in enumerate(bmap.bodies) if b.foot]]
    out = _mesh_points(human, bmap, scaled, 0.5, feet)
    k_root = next(k for k, b in enumerate(bmap.bodies) if b.joint == bmap.root)
    np.testing.assert_allclose(out[:, k_root], scaled[:, human.index(bmap.root)])


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(T, K, 4) wxyz, (K, 3) -> (T, K, 3), by MuJoCo's own rotation."""
    out = np.empty(quat.shape[:-1] + (3,))
    for t, k in np.ndindex(out.shape[:-1]):
        mujoco.mju_rotVecQuat(out[t, k], v[k], quat[t, k])
    return out


def test_the_ik_with_the_mesh_follows_and_needs_its_points():
    human, bmap, robot, targets = _targets()
    names = tuple(b.robot for b in bmap.bodies)
    with_mesh = MinkIK(robot, names, IKParams()).solve(targets, human.fps).qpos
    without = MinkIK(robot, names, dataclasses.replace(IKParams(), mesh_weight=0.0))
    assert without.mesh is None
    plain = without.solve(targets, human.fps).qpos
    assert np.isfinite(with_mesh).all() and with_mesh.shape == plain.shape
    assert not np.allclose(with_mesh, plain)  # the term changes the solution
    no_points = dataclasses.replace(targets, mesh_points=None)
    np.testing.assert_array_equal(without.solve(no_points, human.fps).qpos, plain)
    with pytest.raises(ValueError, match="mesh_points"):
        MinkIK(robot, names, IKParams()).solve(no_points, human.fps)
