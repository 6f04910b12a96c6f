"""Independent fidelity metrics (retarget/fidelity.py) on tiny synthetic inputs."""

from __future__ import annotations

import numpy as np
import pytest

from stubborn.motionlib.robot import robot_geometry
from stubborn.retarget.post import fidelity as F


@pytest.fixture(scope="module")
def scanner():
    return F.GeometryScanner(F.LAFAN1_KEYPOINTS)


def _yaw(points: np.ndarray, yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return points @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T


def test_heading_frame_removes_position_and_heading():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(1, 6, 3))
    moved = _yaw(pts, 1.2) + np.array([3.0, -2.0, 0.5])
    np.testing.assert_allclose(F.heading_frame(moved), F.heading_frame(pts), atol=1e-12)
    # the hips land on the lateral axis: left hip at +y, both at the origin's height
    out = F.heading_frame(np.array([[[0.3, 1.0, 1.0], [0.3, 0.0, 1.0], [1.0, 0.5, 0.0]]]))
    np.testing.assert_allclose(out[0, 0], [0.0, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[0, 2], [0.7, 0.0, -1.0], atol=1e-12)  # in front: +x


def test_keypoint_error_fits_one_scale_and_ignores_heading():
    rng = np.random.default_rng(1)
    human = rng.normal(size=(20, 12, 3))
    robot = np.stack([_yaw(0.8 * h, 0.1 * t) + t for t, h in enumerate(human)])
    err, scale = F.keypoint_errors(human, robot)
    assert scale == pytest.approx(0.8)
    assert err.max() < 1e-9
    robot[:, 5] += [0.0, 0.0, 0.1]  # one keypoint 10 cm off (vertical: unaffected by the rooting)
    err, _ = F.keypoint_errors(human, robot)
    assert err[:, 5].mean() == pytest.approx(0.1, rel=0.1)


def test_direction_errors_are_world_angles_of_trunk_pelvis_and_shoulders():
    # hips at +-y, shoulders 0.5 m above them: a square, upright body
    body = np.zeros((1, 12, 3))
    body[0, 0], body[0, 1] = [0.0, 0.1, 0.0], [0.0, -0.1, 0.0]
    body[0, 4], body[0, 9] = [0.0, 0.2, 0.5], [0.0, -0.2, 0.5]
    # the robot: the same body 2x larger, shifted (neither changes a direction), rolled
    # 30 deg about the heading x from the hips' midpoint, as a torso tilted sideways
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    roll = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    robot = 2.0 * body @ roll.T + [1.0, 2.0, 0.3]
    angles = F.direction_errors(body, robot, (4, 9))
    assert set(angles) == {"trunk_up", "pelvis_axis", "shoulder_axis"}
    for a in angles.values():
        assert np.degrees(a[0]) == pytest.approx(30.0)
    # a turn about the trunk's own axis tilts nothing: only the two lateral axes
    yaw = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    angles = F.direction_errors(body, body @ yaw.T, (4, 9))
    assert angles["trunk_up"][0] == pytest.approx(0.0, abs=1e-7)
    assert np.degrees(angles["pelvis_axis"][0]) == pytest.approx(30.0)


def test_planted_height_jerk_and_speed():
    z = np.array([0.1, 0.2, 0.05, 0.3, 0.05])
    assert F.planted_height(z, np.array([1, 0, 1, 0, 1], bool), 5.0) == pytest.approx(0.05)
    t = np.arange(40)[:, None] / 30.0
    assert F.jerk_mean(np.hstack([t**3, -2 * t**3]), 30.0) == pytest.approx(1.5 * 6.0)
    q = np.zeros((10, 2))
    q[5:, 0] = 1.0  # one step of 1 rad at 10 fps on a joint limited to 5 rad/s
    figures = F.speed_figures(q, 10.0, np.array([5.0, 5.0]), 0.9)
    assert figures["joint_speed_ratio_max"] == pytest.approx(2.0)
    assert figures["joint_speed_over_run"] == 1
    assert figures["joint_speed_over_pct"] == pytest.approx(100 / 9)


def test_foot_slide_and_swing_drag():
    fps, T = 30.0, 60
    t = np.arange(T) / fps
    p = F.FidelityParams()
    # planted human foot; robot foot on the floor sliding at 5 cm/s
    ankle = np.zeros((T, 3)) + [0.0, 0.0, 0.08]
    toe = np.zeros((T, 3)) + [0.15, 0.0, 0.02]
    centre = np.stack([0.05 * t, 0 * t, 0 * t + 0.03], axis=1)
    low = np.full(T, 0.003)
    slide, drag, planted = F.foot_figures(
        ankle, toe, low, centre, fps, 0.02, np.ones(T, bool), 1.0, p
    )
    assert slide.size == T == planted.sum() and slide.mean() == pytest.approx(0.05)
    assert drag.size == 0
    # swinging human foot at 1 m/s, rising 10 cm (half of the frames planted first for the
    # planted height); robot foot 2 cm up: drags; robot foot as high as the human: does not
    moving = t > 1.0
    ankle[moving] += np.stack([t[moving] - 1.0, 0 * t[moving], np.full(moving.sum(), 0.1)], axis=1)
    toe[moving] += np.stack([t[moving] - 1.0, 0 * t[moving], np.full(moving.sum(), 0.1)], axis=1)
    low[moving] = 0.02
    _, drag, _ = F.foot_figures(ankle, toe, low, centre, fps, 0.02, np.ones(T, bool), 1.0, p)
    assert drag.size > 20 and drag.mean() > 0.9
    _, drag, _ = F.foot_figures(ankle, toe, low, centre, fps, 0.02, np.ones(T, bool), 0.2, p)
    assert not drag.any()  # scaled clearance 2 cm
    # in flight (no human joint near the floor) there is no swing frame
    _, drag, _ = F.foot_figures(ankle, toe, low, centre, fps, 0.02, np.zeros(T, bool), 1.0, p)
    assert drag.size == 0


def test_resample_points_matches_the_library_grid():
    x = np.arange(31, dtype=float)[:, None]  # 1 s at 30 fps
    y = F.resample_points(x, 30.0, 50.0)
    assert len(y) == 51 and y[-1, 0] == pytest.approx(30.0) and y[1, 0] == pytest.approx(0.6)


def test_mesh_model_uses_urdf_geometry_and_excludes_only_nearest_geometric_ancestors(scanner):
    m = scanner.model
    import mujoco

    types = [
        m.geom_type[g] for g in range(m.ngeom) if m.geom_conaffinity[g] and m.geom_bodyid[g] > 0
    ]
    assert types.count(mujoco.mjtGeom.mjGEOM_MESH) == 24
    assert types.count(mujoco.mjtGeom.mjGEOM_SPHERE) == 8
    assert types.count(mujoco.mjtGeom.mjGEOM_CYLINDER) == 4
    excluded = {
        tuple(sorted((m.body(s >> 16).name, m.body(s & 0xFFFF).name))) for s in m.exclude_signature
    }
    # the hip pitch link's parent (pelvis) carries its geometry on a fixed child: excluded
    assert tuple(sorted(("pelvis_contour_link", "left_hip_pitch_link"))) in excluded
    # the torso's nearest ancestor with geometry is the pelvis (the waist links have none)
    assert tuple(sorted(("pelvis_contour_link", "torso_link"))) in excluded
    # non-adjacent pairs are not
    assert tuple(sorted(("left_hip_roll_link", "left_wrist_yaw_link"))) not in excluded
    assert tuple(sorted(("pelvis_contour_link", "left_hip_roll_link"))) not in excluded


def test_scan_default_pose_is_clear_and_crossed_legs_and_sunk_root_are_found(scanner):
    robot = robot_geometry()
    names = list(robot.cfg.joint_names)
    q = np.tile(robot.default_qpos, (3, 1))
    q[1, robot.joint_qpos[names.index("left_hip_roll_joint")]] = -0.5
    q[1, robot.joint_qpos[names.index("right_hip_roll_joint")]] = 0.5
    q[2, 2] -= 0.05
    scan = scanner(q)
    assert scan.self_depth[0] == 0.0 and scan.floor_depth[0] == 0.0
    assert 0.0 <= scan.foot_low["left"][0] < 0.01  # the default pose stands on its sole spheres
    assert scan.self_depth[1] > 0.05
    names_hit = {scanner.model.body(int(b)).name for b in scan.self_pair[1]}
    assert names_hit <= {
        "left_hip_yaw_link",
        "right_hip_yaw_link",
        "left_knee_link",
        "right_knee_link",
    }
    assert (
        scan.floor_depth[2] == pytest.approx(-scan.foot_low["left"][2], abs=1e-6)
        and scan.floor_depth[2] > 0.04
    )


def test_report_of_a_retargeted_walk(scanner):
    """End to end on a synthetic walk: the figures exist, are finite, and a plain walk scores well."""
    from stubborn.retarget.io import to_human_motion
    from stubborn.retarget.pipeline import Retargeter
    from tests.fixtures.synthetic import make_lafan1_walk

    human = to_human_motion(make_lafan1_walk(3.0, 30.0, seed=2), name="walk")
    traj, _ = Retargeter().retarget(human)
    report = F.fidelity_report(human, traj, scanner)
    assert all(np.isfinite(v) for v in report.values())
    assert report["keypoint_err_mean_mm"] < 80
    assert report["self_collision_pct"] == 0.0
    assert report["floor_penetration_max_mm"] < 5.0
    assert report["low_pct"] == 0.0
    assert 0.5 < report["keypoint_scale"] < 1.0  # the G1 is smaller than the actor
    # worst windows: a clip shorter than a window has one, the whole clip, at its mean
    from stubborn.motionlib.windows import stored_windows

    ((start, end, value),) = stored_windows(report)["keypoint_err_mm"]
    assert (start, end) == (0.0, report["eval_frames"] / 30.0)
    assert value == pytest.approx(report["keypoint_err_mean_mm"])
