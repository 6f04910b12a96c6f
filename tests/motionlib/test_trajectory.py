"""Robot trajectories: resampling, angular velocity, the library frames derived from them."""

import numpy as np
import pytest

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import BatchedFK, build_mj_model
from stubborn.motionlib.trajectory import (
    FRAME_FIELDS,
    angular_velocity,
    library_frames,
    resample,
)
from tests.fixtures.trajectories import walk_trajectory


@pytest.fixture(scope="module")
def fk():
    return BatchedFK(build_mj_model())


def test_resample_keeps_duration_and_interpolates():
    tr = walk_trajectory(seconds=2.0, fps=30.0)
    out = resample(tr, 50.0)
    duration = (tr.num_frames - 1) / 30.0
    assert out.num_frames == int(np.floor(duration * 50 + 1e-9)) + 1
    np.testing.assert_allclose(out.root_pos[0], tr.root_pos[0])
    # frame 5 at 50 Hz is t = 0.1 s = source frame 3 exactly
    np.testing.assert_allclose(out.joint_pos[5], tr.joint_pos[3], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(out.root_quat, axis=1), 1.0)
    np.testing.assert_allclose(Q.yaw(out.root_quat[5]), Q.yaw(tr.root_quat[3]), atol=1e-9)


def test_angular_velocity_of_constant_rotation():
    dt = 0.02
    w = np.array([0.3, -0.5, 1.2])
    q = Q.from_axis_angle(np.arange(50)[:, None] * dt * w)
    np.testing.assert_allclose(angular_velocity(q, dt), np.tile(w, (50, 1)), atol=1e-9)


def test_library_frames_are_consistent(fk):
    tr = walk_trajectory(fps=50.0)
    f = library_frames(tr, 50.0, fk)
    assert set(f) == set(FRAME_FIELDS)
    dt = 0.02
    # body velocities equal finite differences of body positions (interior frames)
    fd = (f["body_pos_w"][2:] - f["body_pos_w"][:-2]) / (2 * dt)
    np.testing.assert_allclose(f["body_lin_vel_w"][1:-1], fd, atol=0.02)
    np.testing.assert_allclose(f["body_pos_w"][:, 0], f["root_pos"], atol=1e-6)
    assert (
        np.sum(f["body_quat_w"][1:] * f["body_quat_w"][:-1], axis=-1) > 0
    ).all()  # no sign flips
