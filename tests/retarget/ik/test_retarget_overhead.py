"""Arms overhead on AMASS input: the G1 shoulder crosses between its pitch branches smoothly.

Jumping jacks and arm raises (`fixtures/amass_overhead.py`, 120 Hz SMPL+H files) through the
whole pipeline, scored by the independent checker's definitions (`post/fidelity.py`: 30 fps after
the library's 50 Hz): no joint above 0.9 x its velocity limit, no run at the limit, bounded jerk,
no self-collision, no floor penetration, and the keypoints still followed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from stubborn.retarget.io.amass import read_amass
from stubborn.retarget.pipeline import RetargetConfig, Retargeter
from tests.fixtures.amass_overhead import make_amass_arm_raises, make_amass_jumping_jacks
from tests.fixtures.amass_synthetic import write_smplh_npz

CLIPS = {
    # clip: (poses, mean jerk bound rad/s^3; the jacks' own arm motion is about 1,500). With the
    # interaction mesh (ik/mink_mesh.py, upright weight) 1,700 / 2,130 / 187 against 1,640 /
    # 1,790 / 115 without, for keypoint errors 31 / 47 / 37 against 41 / 53 / 46 mm
    "jumping_jacks": (lambda: make_amass_jumping_jacks(3.0), 2_000.0),
    # upper arms turning inwards on the way up: the path into the shoulder pitch's second branch
    "jumping_jacks_palms_back": (lambda: make_amass_jumping_jacks(3.0, twist=-1.5), 2_500.0),
    "arm_raises": (lambda: make_amass_arm_raises(6.0), 200.0),
}


@pytest.fixture(scope="module")
def retargeter():
    return Retargeter()


def _retarget(retargeter, tmp_path, name):
    path = write_smplh_npz(tmp_path / f"{name}.npz", *CLIPS[name][0](), fps=120.0)
    traj, _ = retargeter.retarget(read_amass(path))
    return traj


@pytest.mark.parametrize("name", list(CLIPS))
def test_arms_overhead_stay_below_the_speed_limits(retargeter, tmp_path, name):
    traj = _retarget(retargeter, tmp_path, name)
    q = traj.quality
    assert q["joint_speed_over_pct"] == 0.0, q  # no frame above 0.9 x the limit
    assert q["joint_speed_ratio_max"] < 0.9
    assert q["jerk_mean"] < CLIPS[name][1]
    assert q["self_collision_pct"] <= 1.0
    assert q["floor_penetration_max_mm"] <= 5.0
    assert q["keypoint_err_mean_mm"] <= 65.0  # the figures are not bought by arms left behind


def test_without_the_fix_the_shoulders_hit_their_limits_and_get_trapped(tmp_path):
    """The jumping jacks with the upper arms turning inwards, with the previous-frame and twist
    costs off, the full speed budget (in the IK and the cleanup), the URDF's shoulder pitch range
    and no rejoining: the shoulders change branch at the velocity limit and end up in the
    backward pitch branch, far from the keypoints. The interaction mesh is off too: it came
    later, and with it on these shoulders stay below their limits even without the fixes."""
    config = RetargetConfig()
    old = {
        "mesh_weight": 0.0,
        "previous_weight": 0.0,
        "speed_fraction": 1.0,
        "shoulder_pitch_max": np.pi,
        "posture_joints": (),
        "rejoin": False,
    }
    traj = _retarget(
        Retargeter(
            replace(
                config,
                ik=replace(config.ik, **old),
                cleanup=replace(config.cleanup, speed_fraction=1.0),
            )
        ),
        tmp_path,
        "jumping_jacks_palms_back",
    )
    assert traj.quality["joint_speed_over_pct"] > 0.0
    assert traj.quality["keypoint_err_mean_mm"] > 65.0
