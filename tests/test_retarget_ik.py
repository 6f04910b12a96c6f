"""The IK stage: the IKSolver contract of both backends, and the corrected collision limit checked
against the pinned mink's own CollisionAvoidanceLimit."""

from __future__ import annotations

import mink
import mujoco
import numpy as np
import pytest

from stubborn.motionlib.robot import robot_geometry
from stubborn.retarget.ik import IKParams, IKSolution, MinkIK, PlacoIK
from stubborn.retarget.ik.mink_limits import GapLimit
from stubborn.retarget.io import MotionFileError, to_human_motion
from stubborn.retarget.io.amass import read_amass
from stubborn.retarget.mapping import build_targets, load_body_map
from stubborn.retarget.pipeline import Retargeter, decimate
from tests.fixtures.amass_overhead import make_amass_jumping_jacks
from tests.fixtures.amass_synthetic import write_smplh_npz
from tests.fixtures.synthetic_variants import make_varied_clip

GAIN, MARGIN, DETECT = 0.5, 0.005, 0.15


@pytest.fixture(scope="module")
def ik_model():
    """The mink backend's model (robot geoms given contype 1 for mink's pair filter) and its
    self-collision pairs."""
    robot = robot_geometry()
    ik = MinkIK(robot, ("pelvis",), IKParams())
    return ik.self_limit.model, [(list(a), list(b)) for a, b in robot.self_pairs if a and b]


def _random_poses(model, n: int, seed: int = 0):
    """n configurations with the joints drawn uniformly in their ranges (arms cross the body)."""
    rng = np.random.default_rng(seed)
    robot = robot_geometry()
    lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
    for _ in range(n):
        q = robot.default_qpos.copy()
        q[robot.joint_qpos] = rng.uniform(lo, hi)
        yield q


def test_gap_limit_is_minks_bound_per_step_and_pushes_out_of_penetration(ik_model):
    model, pairs = ik_model
    ours = GapLimit(model, pairs, GAIN, MARGIN, DETECT)
    theirs = mink.CollisionAvoidanceLimit(
        model,
        pairs,
        gain=GAIN,
        minimum_distance_from_collisions=MARGIN,
        collision_detection_distance=DETECT,
    )
    assert ours.geom_id_pairs == theirs.geom_id_pairs
    dt = 1.0 / 30.0
    outside = inside = 0
    for q in _random_poses(model, 40):
        conf = mink.Configuration(model, q)
        a, b = ours.compute_qp_inequalities(conf, dt), theirs.compute_qp_inequalities(conf, dt)
        active = np.isfinite(b.h)  # ours returns only the pairs within reach, in mink's order
        if not active.any():
            assert a.G is None
            continue
        np.testing.assert_allclose(a.G, b.G[active], atol=1e-12)  # the same distance rows
        bh = b.h[active]
        far = bh > 0  # outside the margin mink bounds the velocity: ours = mink's * dt
        np.testing.assert_allclose(a.h[far], bh[far] * dt, rtol=1e-12, atol=1e-15)
        near = bh == 0  # inside the margin mink only forbids approaching; ours opens it
        assert np.all(a.h[near] <= 0.0)
        outside += int(far.sum())
        inside += int((a.h[near] < 0).sum())
    assert outside > 0 and inside > 0  # both regimes were exercised


def test_near_pairs_keep_every_pair_within_the_distance(ik_model):
    model, pairs = ik_model
    limit = GapLimit(model, pairs, GAIN, MARGIN, DETECT)
    data = mujoco.MjData(model)
    fromto = np.empty(6)
    for q in _random_poses(model, 20, seed=1):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        for distance in (0.0, DETECT):
            kept = set(limit.near_pairs(data, distance).tolist())
            for idx, (g1, g2) in enumerate(limit.geom_id_pairs):
                if mujoco.mj_geomDistance(model, data, g1, g2, distance, fromto) < distance:
                    assert idx in kept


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
