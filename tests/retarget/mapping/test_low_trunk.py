"""The trunk's orientation weight where the body is low (`mapping/targets.py`, LowTrunkParams)."""

from __future__ import annotations

import numpy as np
import pytest

from stubborn.motionlib.robot import robot_geometry
from stubborn.retarget.mapping import LowTrunkParams, load_body_map
from stubborn.retarget.mapping.targets import _low_fraction, _orientation_weights


def test_trunk_orientation_weighs_more_where_the_body_is_low():
    robot = robot_geometry()
    bmap = load_body_map("lafan1")
    params = LowTrunkParams(gain=3.0)
    base = np.array([b.orientation_weight for b in bmap.bodies])
    trunk = np.array([b.robot in params.bodies for b in bmap.bodies])
    assert trunk.sum() == 2  # pelvis and torso
    sole = robot.soles["left"]
    standing = (
        robot.point("left_hip_roll_link+right_hip_roll_link")[2]
        - robot.point(sole.body)[2]
        + sole.height
    )
    assert 0.6 < standing < 0.9  # m, the G1's hips above the floor
    heights = np.array([1.0, params.height + params.fade, params.height + 0.5 * params.fade])
    heights = np.concatenate([heights, [params.height, 0.3]]) * standing
    root = np.zeros((len(heights), 3))
    root[:, 2] = heights
    low = _low_fraction(robot, root, params)
    np.testing.assert_allclose(low, [0.0, 0.0, 0.5, 1.0, 1.0])
    w = _orientation_weights(bmap, low, params)
    np.testing.assert_allclose(w[:, ~trunk], np.tile(base[~trunk], (len(root), 1)))
    np.testing.assert_allclose(w[:2, trunk], np.tile(base[trunk], (2, 1)))  # standing
    np.testing.assert_allclose(w[2, trunk], 2.0 * base[trunk])  # half faded in
    np.testing.assert_allclose(w[3:, trunk], np.tile(3.0 * base[trunk], (2, 1)))  # low
    assert _orientation_weights(bmap, low, LowTrunkParams(gain=1.0)) == pytest.approx(
        np.tile(base, (len(root), 1))
    )
