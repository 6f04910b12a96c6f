"""The IK stage: the IKSolver contract of both backends, and the corrected collision limit checked
against the pinned mink's own CollisionAvoidanceLimit."""

from __future__ import annotations

import copy
import dataclasses

import mink
import mujoco
import numpy as np
import pytest

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import (
    chain_hinges,
    robot_geometry,
    self_collision_pairs,
    urdf_collision_model,
)
from stubborn.retarget.ik import IKParams, IKSolution, MinkIK, PlacoIK
from stubborn.retarget.ik.base import extrapolate_root
from stubborn.retarget.ik.mink_limits import ContactGapLimit
from stubborn.retarget.io import HumanMotion, MotionFileError, to_human_motion
from stubborn.retarget.io.amass import read_amass
from stubborn.retarget.mapping import build_targets, load_body_map
from stubborn.retarget.pipeline import Retargeter, decimate
from tests.fixtures.amass_overhead import make_amass_jumping_jacks
from tests.fixtures.amass_synthetic import write_smplh_npz
from tests.fixtures.synthetic import make_lafan1_walk
from tests.fixtures.synthetic_variants import make_varied_clip

GAIN, MARGIN, DETECT, FLOOR_DETECT = 0.5, 0.005, 0.1, 0.05


def _limit_and_pairs():
    """A ContactGapLimit on a copy of the URDF collision model, mink's
    CollisionAvoidanceLimit over the same self-collision pairs, and one over the floor pairs."""
    robot = robot_geometry()
    model = copy.deepcopy(urdf_collision_model(robot.cfg))
    floor = model.geom(robot.floor_geom).id
    robot_geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] > 0]
    mink_self = mink.CollisionAvoidanceLimit(
        model,
        [([a], [b]) for a, b in self_collision_pairs(model)],
        gain=GAIN,
        minimum_distance_from_collisions=MARGIN,
        collision_detection_distance=DETECT,
    )
    mink_floor = mink.CollisionAvoidanceLimit(
        model,
        [([floor], robot_geoms)],
        gain=GAIN,
        minimum_distance_from_collisions=0.0,
        collision_detection_distance=FLOOR_DETECT,
    )
    ours = ContactGapLimit(model, GAIN, MARGIN, DETECT, world_detection_distance=FLOOR_DETECT)
    return ours, mink_self, mink_floor


def _random_poses(n: int, seed: int = 0):
    """n configurations with the joints drawn uniformly in their ranges (arms cross the body)
    and the pelvis 0.2-0.8 m high (some bodies below the floor)."""
    rng = np.random.default_rng(seed)
    robot = robot_geometry()
    lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
    for _ in range(n):
        q = robot.default_qpos.copy()
        q[robot.joint_qpos] = rng.uniform(lo, hi)
        q[2] = rng.uniform(0.2, 0.8)
        yield q


def test_contact_gap_limit_is_minks_bound_per_step_on_every_pair_within_reach():
    """MuJoCo's contacts with the margins set find exactly the pairs mink's pair loop finds
    within reach, with mink's rows (from mj_geomDistance and mj_jac); the bound is mink's times
    dt outside d_min, and inside it pushes out (mink's only forbids approaching)."""
    ours, mink_self, mink_floor = _limit_and_pairs()
    dt = 1.0 / 30.0
    outside = inside = floor_rows = 0
    for q in _random_poses(40):
        conf = mink.Configuration(ours.model, q)
        a = ours.compute_qp_inequalities(conf, dt)
        con = conf.data.contact
        pairs = [tuple(sorted(g)) for g in con.geom[: conf.data.ncon].tolist()]
        for theirs in (mink_self, mink_floor):
            b = theirs.compute_qp_inequalities(conf, dt)
            found = {p: i for i, p in enumerate(theirs.geom_id_pairs) if np.isfinite(b.h[i])}
            assert {p for p in pairs if p in set(theirs.geom_id_pairs)} == set(found)
            for pair, i in found.items():
                # the deepest of the pair's contacts (a plane and a mesh give several)
                rows = [k for k, p in enumerate(pairs) if p == pair]
                k = rows[int(np.argmin(con.dist[rows]))]
                if con.dist[k] >= 0.0:  # a gap: the same nearest points, the same row
                    np.testing.assert_allclose(a.G[k], b.G[i], atol=1e-9)
                elif con.dist[k] > -0.01:  # MuJoCo's penetration solver, reached two ways,
                    # agrees on the direction of a shallow penetration (a deeper one, such as
                    # a random pose's arm through the torso, may have two about equally good)
                    cos = a.G[k] @ b.G[i] / np.linalg.norm(a.G[k]) / np.linalg.norm(b.G[i])
                    assert cos > 0.98
                if b.h[i] > 0:  # outside d_min mink bounds the velocity: ours = mink's * dt
                    np.testing.assert_allclose(a.h[k], b.h[i] * dt, rtol=1e-6, atol=1e-9)
                    outside += 1
                else:  # inside d_min mink only forbids approaching; ours opens the gap
                    assert a.h[k] <= 0.0
                    inside += a.h[k] < 0
                floor_rows += theirs is mink_floor
    assert outside > 0 and inside > 0 and floor_rows > 0  # every regime was exercised


def test_world_contacts_stay_within_their_own_detection_distance():
    """A world detection distance below half the other (its margin would be negative) still
    bounds the floor rows: the farther floor contacts are dropped."""
    model = copy.deepcopy(urdf_collision_model())
    limit = ContactGapLimit(model, GAIN, MARGIN, 0.1, world_detection_distance=0.02)
    floor_rows = 0
    for q in _random_poses(10, seed=3):
        conf = mink.Configuration(model, q)
        c = limit.compute_qp_inequalities(conf, 1.0 / 30.0)
        data = conf.data
        world = (model.geom_bodyid[data.contact.geom[: data.ncon]] == 0).any(axis=1)
        dist = data.contact.dist[: data.ncon]
        kept = (dist < 0.02) | ~world
        assert len(c.h) == kept.sum()
        np.testing.assert_allclose(c.h[world[kept]], GAIN * dist[kept & world])
        floor_rows += int((world & kept).sum())
    assert floor_rows > 0


def test_sinking_dofs_are_the_hinges_moving_every_penetrating_pair():
    robot = robot_geometry()
    ik = MinkIK(robot, ("pelvis",), IKParams())
    model, data = ik.configuration.model, ik.configuration.data
    fromto = np.empty(6)
    checked = 0
    for q in _random_poses(10, seed=1):
        ik.configuration.update(q)
        want = np.zeros(model.nv, dtype=bool)
        for g1, g2 in self_collision_pairs(model):
            if mujoco.mj_geomDistance(model, data, g1, g2, 0.0, fromto) < 0.0:
                for g in (g1, g2):
                    want[model.jnt_dofadr[chain_hinges(model, model.geom_bodyid[g])]] = True
        got = ik._sinking_dofs()
        assert (got is None and not want.any()) or np.array_equal(got, want)
        checked += want.any()
    assert checked > 0


def test_without_self_collision_only_the_floor_bounds_the_step():
    ik = MinkIK(robot_geometry(), ("pelvis",), IKParams(collision=False))
    limit, model, data = ik.collision_limit, ik.configuration.model, ik.configuration.data
    rows = 0
    for q in _random_poses(5, seed=2):
        ik.configuration.update(q)
        rows += int(limit.compute_qp_inequalities(ik.configuration, 1.0 / 30.0).G is not None)
        assert (model.geom_bodyid[data.contact.geom[: data.ncon]] == 0).any(axis=1).all()
    assert rows > 0


@pytest.mark.parametrize("backend", [MinkIK, PlacoIK])
def test_backends_return_an_ik_solution(backend):
    robot = robot_geometry()
    bmap = load_body_map("lafan1")
    human = to_human_motion(make_varied_clip(0.5, 30.0, seed=3), name="short")
    targets = build_targets(human, bmap, robot)
    solution = backend(robot, tuple(b.robot for b in bmap.bodies), IKParams()).solve(
        targets, human.fps
    )
    assert isinstance(solution, IKSolution)
    assert (
        solution.qpos.shape == (human.num_frames, robot.model.nq)
        and np.isfinite(solution.qpos).all()
    )
    assert solution.first_frame_iters >= 1 and solution.iterations >= human.num_frames - 1


@pytest.mark.parametrize("backend", [MinkIK, PlacoIK])
def test_ik_keeps_the_speed_budget_and_the_narrowed_shoulder_range(backend, tmp_path):
    """Jumping jacks ask the shoulders for more than their speed (a pitch branch change) and
    lead them into the backward pitch branch: the IK stays within speed_fraction x the limits
    and below shoulder_pitch_max."""
    robot = robot_geometry()
    bmap = load_body_map("smpl")
    path = write_smplh_npz(
        tmp_path / "jacks.npz", *make_amass_jumping_jacks(1.5, twist=-1.5), fps=120.0
    )
    human = decimate(read_amass(path), 60.0)
    params = IKParams()
    ik = backend(robot, tuple(b.robot for b in bmap.bodies), params)
    qpos = ik.solve(build_targets(human, bmap, robot), human.fps).qpos
    joints = qpos[:, robot.joint_qpos]  # (T, 29) rad
    speed = np.abs(np.diff(joints, axis=0)) * human.fps  # (T-1, 29) rad/s
    assert (speed <= params.speed_fraction * robot.cfg.velocity_limit * (1 + 1e-6)).all()
    for name, upper in params.upper_ranges().items():
        assert joints[:, robot.cfg.joint_names.index(name)].max() <= upper + 1e-6


def test_an_ik_failure_names_its_frame(monkeypatch):
    calls = []

    def failing(self, *args):
        calls.append(1)
        if len(calls) == 4:  # frame 0, 1, 2 solve; frame 3 fails
            raise RuntimeError("boom")
        return 1

    monkeypatch.setattr(MinkIK, "_iterate", failing)
    human = to_human_motion(make_varied_clip(0.5, 30.0, seed=3), name="short")
    with pytest.raises(MotionFileError) as err:
        Retargeter().retarget(human)
    assert err.value.frame == 3 and "IK failed (RuntimeError: boom)" in str(err.value)


def _arm_over_the_head_and_down() -> HumanMotion:
    """A 6 s synthetic walk whose left arm rises sideways over the head (past the G1's shoulder
    roll limit), stays there, and comes back down."""
    clip = make_lafan1_walk(6.0, 30.0, 0)
    t = np.arange(clip.num_frames) / 30.0
    up = np.clip(np.minimum(t - 0.5, 5.0 - t) / 1.5, 0.0, 1.0)
    motion = clip.motion.copy()
    motion[:, clip.channel_columns()[clip.joint_names.index("LeftArm")][0]] += 170.0 * up
    return to_human_motion(dataclasses.replace(clip, motion=motion), name="arm up")


def test_an_arm_that_comes_down_leaves_the_shoulder_roll_limit():
    """Without the shoulder twist cost, the previous-frame cost and the shoulder pitch cap the
    shoulder slides onto the Euler-equivalent branch over the head (pitch + pi, roll pi - roll,
    yaw + pi) and is still pinned at its roll limit when the arm hangs again (measured on this
    clip) unless the IK rejoins (re-seeds the limb caught off its targets: ik/mink_rejoin.py);
    with the defaults it ends back near its default pose."""
    robot = robot_geometry()
    bmap = load_body_map("lafan1")
    human = _arm_over_the_head_and_down()
    targets = build_targets(human, bmap, robot)
    names = list(robot.cfg.joint_names)
    roll = robot.joint_qpos[names.index("left_shoulder_roll_joint")]
    pitch = robot.joint_qpos[names.index("left_shoulder_pitch_joint")]
    bodies = tuple(b.robot for b in bmap.bodies)
    # the interaction mesh off too (it came later): with it the loose arm ends on the same wrong
    # branch over the head (pitch -2.15 rad) but short of the roll limit (1.80 rad)
    rejoins = dataclasses.replace(
        IKParams(),
        posture_joints=(),
        previous_weight=0.0,
        shoulder_pitch_max=np.inf,
        mesh_weight=0.0,
    )
    loose = dataclasses.replace(rejoins, rejoin=False)
    qpos = {
        key: MinkIK(robot, bodies, params).solve(targets, human.fps).qpos
        for key, params in (("loose", loose), ("rejoins", rejoins), ("default", IKParams()))
    }
    end = {key: q[-1, [pitch, roll]] for key, q in qpos.items()}
    assert qpos["default"][:, pitch].max() <= IKParams().shoulder_pitch_max + 1e-6
    top = robot.joint_range[names.index("left_shoulder_roll_joint"), 1]
    assert end["loose"][1] > top - 0.05, end  # stuck at the roll limit
    assert np.all(np.abs(end["default"]) < 0.5), end  # the arm hangs: shoulder near zero
    assert np.all(np.abs(end["rejoins"]) < 0.5), end  # re-seeded off the roll limit


def test_the_warm_start_root_continues_at_constant_velocity():
    """extrapolate_root: position 2 p1 - p0, and the rotation from q0 to q1 applied once more
    (checked against the quaternion module's products)."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        q0, q1 = (np.r_[rng.normal(size=3), Q.normalize(rng.normal(size=4))] for _ in range(2))
        g = extrapolate_root(q1, q0)
        np.testing.assert_allclose(g[:3], 2 * q1[:3] - q0[:3])
        want = Q.normalize(Q.mul(Q.mul(q1[3:7], Q.conj(q0[3:7])), q1[3:7]))
        np.testing.assert_allclose(g[3:7], want, atol=1e-12)
