"""The test-set generators of tests/fixtures/source_variants.py: mirror, reverse, speed, glitch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stubborn.motionlib import quat as Q
from stubborn.retarget.io import local_pose, read_motion, to_human_motion, world_pose
from stubborn.retarget.mapping import load_body_map
from stubborn.retarget.mapping.calibration import calibrated_offsets
from tests.fixtures import lafan_as_amass as AMASS
from tests.fixtures import source_variants as V
from tests.fixtures.real_clips import lafan1_folder
from tests.fixtures.synthetic_variants import make_varied_clip


@pytest.fixture(scope="module")
def human():
    return to_human_motion(make_varied_clip(4.0, 30.0, seed=2), name="varied")


def _bones(h) -> np.ndarray:
    """(T, J-1) m lengths of every bone."""
    c = np.flatnonzero(h.parents >= 0)
    return np.linalg.norm(h.joint_pos_w[:, c] - h.joint_pos_w[:, h.parents[c]], axis=-1)


def test_mirror_is_a_valid_motion_and_its_own_inverse(human):
    m = V.mirror(human)
    # rigid bones, as long as the counterpart's; world poses compose from the mirrored rest offsets
    assert np.ptp(_bones(m), axis=0).max() < 1e-9
    np.testing.assert_allclose(
        _bones(m)[0], np.linalg.norm(m.rest_offsets[m.parents >= 0], axis=-1), atol=1e-9
    )
    q, off = local_pose(m)
    np.testing.assert_allclose(world_pose(m.parents, q, off)[0], m.joint_pos_w, atol=1e-12)
    assert np.allclose(
        np.linalg.det(Q.to_matrix(m.joint_quat_w)), 1.0
    )  # rotations, not reflections
    # the left hand goes where the right one was, reflected in the sagittal plane (y: lateral)
    assert np.array_equal(V.lateral_axis(human), [0.0, 1.0, 0.0])
    left, right = human.index("LeftHand"), human.index("RightHand")
    np.testing.assert_allclose(m.joint_pos_w[:, left], human.joint_pos_w[:, right] * [1, -1, 1])
    # the frames keep the skeleton's conventions: the same twist flips calibrated (this synthetic
    # skeleton's legs have the other convention from LAFAN1's: all six flip, on both)
    bmap = load_body_map("lafan1")
    assert calibrated_offsets(m, bmap)[1] == calibrated_offsets(human, bmap)[1]
    twice = V.mirror(m)
    assert np.array_equal(twice.joint_pos_w, human.joint_pos_w)
    assert np.array_equal(twice.joint_quat_w, human.joint_quat_w)
    assert np.array_equal(twice.rest_offsets, human.rest_offsets)


def test_mirror_names():
    assert V.mirror_name("LeftUpLeg") == "RightUpLeg" and V.mirror_name("R_Wrist") == "L_Wrist"
    assert V.mirror_name("Spine1") == "Spine1"


def test_speed_resamples_in_time_with_rigid_bones(human):
    fast = V.speed(human, 2.0)
    assert fast.num_frames == (human.num_frames - 1) // 2 + 1 and fast.fps == human.fps
    np.testing.assert_allclose(fast.joint_pos_w, human.joint_pos_w[::2], atol=1e-12)
    faster = V.speed(human, 1.5)
    assert faster.num_frames == int((human.num_frames - 1) / 1.5) + 1
    np.testing.assert_allclose(faster.joint_pos_w[::2], human.joint_pos_w[::3], atol=1e-12)
    assert np.ptp(_bones(faster), axis=0).max() < 1e-9  # between frames as well
    # an in-between frame lies between its neighbours: the root half way
    np.testing.assert_allclose(
        faster.joint_pos_w[1, 0], 0.5 * (human.joint_pos_w[1, 0] + human.joint_pos_w[2, 0])
    )


def test_reverse(human):
    r = V.reverse(human)
    assert np.array_equal(r.joint_pos_w[0], human.joint_pos_w[-1]) and r.name == "varied_rev"


def test_glitches_are_seeded_and_only_touch_their_frames(human):
    a, glitches = V.glitch(human, seed=5, count=4)
    b, same = V.glitch(human, seed=5, count=4)
    assert glitches == same and np.array_equal(a.joint_pos_w, b.joint_pos_w)
    assert [g.kind for g in glitches] == ["flip", "jump", "flip", "jump"]
    hit = np.zeros(human.num_frames, bool)
    q0, _ = local_pose(human)
    q1, _ = local_pose(a)
    for g in glitches:
        frames = np.arange(g.first, g.last + 1)
        assert 1 <= len(frames) <= 3
        hit[frames] = True
        j = human.index(g.joint)
        if g.kind == "flip":  # the joint's local rotation turned half a turn
            angle = 2 * np.arccos(np.clip(np.abs(np.sum(q0[frames, j] * q1[frames, j], -1)), 0, 1))
            np.testing.assert_allclose(angle, np.pi, atol=1e-6)
        else:  # one joint thrown 0.3-0.6 m, nothing else on that frame
            moved = np.linalg.norm(a.joint_pos_w[frames] - human.joint_pos_w[frames], axis=-1)
            assert np.all((moved[:, j] >= 0.3) & (moved[:, j] <= 0.6))
            assert np.all(np.delete(moved, j, axis=1) == 0)
    assert np.array_equal(a.joint_pos_w[~hit], human.joint_pos_w[~hit])


def test_variant_names_every_generator(human):
    for v in V.VARIANTS:
        assert V.variant(human, v).num_frames > 0
    with pytest.raises(ValueError, match="unknown variant"):
        V.variant(human, "sideways")


@pytest.mark.skipif(
    lafan1_folder() is None, reason="real LAFAN1 clips (../shared/lafan1) not present"
)
def test_mirror_of_a_real_clip_keeps_its_bones_and_comes_back():
    human = read_motion(lafan1_folder() / "dance1_subject1.bvh", "dance1_subject1")
    m = V.mirror(human)
    assert np.ptp(_bones(m), axis=0).max() < 1e-6
    assert calibrated_offsets(m, load_body_map("lafan1"))[1] == []
    assert np.array_equal(V.mirror(m).joint_pos_w, human.joint_pos_w)


def test_spin_turns_the_whole_body_once_at_the_peak_rate(human):
    h = dataclasses.replace(
        human,
        joint_pos_w=np.tile(human.joint_pos_w[:1], (300, 1, 1)),
        joint_quat_w=np.tile(human.joint_quat_w[:1], (300, 1, 1)),
    )
    s = V.spin(h, rate=10.0, every=5.0)  # 10 s at 30 fps: turns starting at 2.5 s and 7.5 s
    assert np.ptp(_bones(s), axis=0).max() < 1e-9  # a rigid turn of the whole body
    root = int(np.flatnonzero(h.parents < 0)[0])
    np.testing.assert_allclose(s.joint_pos_w[:, root], h.joint_pos_w[:, root], atol=1e-12)
    yaw = np.unwrap(Q.yaw(s.joint_quat_w[:, root]))
    rate = np.diff(yaw) * h.fps
    assert np.abs(rate).max() == pytest.approx(10.0, rel=0.02)
    assert rate[75:80].min() > 0.0 and rate[225:230].max() < 0.0  # left, then right
    # a whole turn leaves the pose as it was: before, between and after the turns
    n = int(round(4.0 * np.pi / 10.0 * h.fps))
    for t in (0, 75 + n + 5, 299):
        np.testing.assert_allclose(s.joint_pos_w[t], h.joint_pos_w[t], atol=1e-9)


def test_overhead_raises_both_upper_arms_to_the_vertical():
    h = to_human_motion(make_varied_clip(12.0, 30.0, seed=2), name="varied")
    o = V.overhead(h, hold=2.0, fade=0.5, every=10.0)  # one event: 5 s to 8 s
    assert np.ptp(_bones(o), axis=0).max() < 1e-9
    for arm, elbow in (("LeftArm", "LeftForeArm"), ("RightArm", "RightForeArm")):
        a, e = h.index(arm), h.index(elbow)
        bone = o.joint_pos_w[:, e] - o.joint_pos_w[:, a]
        up = bone[:, 2] / np.linalg.norm(bone, axis=-1)
        assert up[165:225].min() > 1.0 - 1e-9  # held straight up from 5.5 s to 7.5 s
        np.testing.assert_allclose(o.joint_pos_w[:140], h.joint_pos_w[:140], atol=1e-9)
    legs = [h.index(j) for j in ("LeftFoot", "RightFoot", "Hips")]
    np.testing.assert_allclose(o.joint_pos_w[:, legs], h.joint_pos_w[:, legs], atol=1e-9)


def test_a_lafan1_performance_as_an_amass_file_turns_every_joint_as_the_actor_did(human):
    """Read back through the AMASS reader: each SMPL joint's world rotation relative to frame 0
    is the LAFAN1 joint's (the constant alignment cancels), on SMPL's own bones; the body's
    lowest joint stays about as high as the actor's (the gait's feet differ in shape, which the
    0.5 s smoothing leaves)."""
    a = V.variant(human, "amass")
    assert a.source_format == "amass-smplh" and a.num_frames == human.num_frames
    assert a.name == human.name
    idx = [human.index(AMASS.SMPL_FROM_LAFAN[n]) for n in a.joint_names]
    R_a = Q.to_matrix(a.joint_quat_w)
    R_h = Q.to_matrix(human.joint_quat_w[:, idx])
    rel_a = R_a @ R_a[:1].transpose(0, 1, 3, 2)
    rel_h = R_h @ R_h[:1].transpose(0, 1, 3, 2)
    np.testing.assert_allclose(rel_a, rel_h, atol=1e-6)
    low_a = a.joint_pos_w[..., 2].min(axis=1)
    low_h = human.joint_pos_w[..., 2].min(axis=1)
    assert abs(np.mean(low_a - low_h)) < 0.005 and np.median(np.abs(low_a - low_h)) < 0.025
    assert np.ptp(_bones(a), axis=0).max() < 1e-6  # rigid SMPL bones
