"""Source cleaning (`retarget/io/cleaning.py`): glitches found and repaired, clean motion untouched."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from stubborn.motionlib import quat as Q
from stubborn.retarget.io import (
    SourceCleanParams,
    clean_source,
    local_pose,
    read_motion,
    to_human_motion,
    world_pose,
)
from stubborn.retarget.io.cleaning import displaced_joints, spikes
from tests.fixtures.real_clips import LAFAN1_CLIPS, lafan1_folder
from tests.fixtures.source_variants import glitch
from tests.fixtures.synthetic import make_lafan1_walk


@pytest.fixture(scope="module")
def walk():
    return to_human_motion(make_lafan1_walk(6.0, 30.0, seed=3), name="walk")


def _with_local(human, q, off):
    pos, quat = world_pose(human.parents, q, off)
    return replace(human, joint_pos_w=pos, joint_quat_w=quat)


def test_local_and_world_pose_are_inverse(walk):
    q, off = local_pose(walk)
    pos, quat = world_pose(walk.parents, q, off)
    np.testing.assert_allclose(pos, walk.joint_pos_w, atol=1e-12)
    assert np.allclose(np.abs(np.sum(quat * walk.joint_quat_w, axis=-1)), 1.0)
    # a BVH joint's offset in its parent's frame is its rest offset, on every frame
    np.testing.assert_allclose(
        off[:, 1:], np.broadcast_to(walk.rest_offsets[1:], off[:, 1:].shape), atol=1e-12
    )


def test_spikes_are_out_and_back_runs_only():
    """A track at 1/frame with a 2-frame excursion of 50, a lasting step of 50 and a 5-frame
    excursion: only the short excursion is a spike (max_speed 10/s at 1 fps, runs <= 3)."""
    x = np.arange(60.0)
    x[10:12] += 50.0  # out and back in 2 frames
    x[30:] += 50.0  # a real fast move: does not come back
    x[45:50] += 50.0  # longer than max_run
    bad = spikes(lambda k: np.abs(x[k:] - x[:-k])[:, None], len(x), 1.0, 10.0, 3)[:, 0]
    assert np.flatnonzero(bad).tolist() == [10, 11]


def test_a_displaced_joint_is_told_from_its_parent(walk):
    """A hand thrown 40 cm off for 2 frames along its bone's sphere (its length kept): the hand is
    displaced, not the forearm, whose offset to the hand is what breaks."""
    q, off = local_pose(walk)
    h, f = walk.index("LeftHand"), walk.index("LeftForeArm")
    pos = walk.joint_pos_w.copy()
    bone = pos[50:52, h] - pos[50:52, f]
    turned = Q.rotate(Q.from_axis_angle(np.array([0.0, 0.0, 2.0])), bone)  # 115 degrees
    pos[50:52, h] = pos[50:52, f] + turned
    hurt = replace(walk, joint_pos_w=pos)
    _, off_hurt = local_pose(hurt)
    out = displaced_joints(pos, off_hurt, walk.parents, 0.05)
    assert np.argwhere(out).tolist() == [[50, h], [51, h]]


def test_injected_glitches_are_repaired_and_counted(walk):
    glitched, glitches = glitch(walk, seed=4, count=4)
    injected = np.zeros(walk.num_frames, bool)
    for g in glitches:
        injected[g.first : g.last + 1] = True
    clean, repairs = clean_source(glitched)
    assert np.array_equal(repairs.frames, injected)
    assert repairs.figures() == {
        "source_repaired_frames": float(injected.sum()),
        "source_repaired_joints": float(len({g.joint for g in glitches})),
    }
    assert {(r[0], r[2], r[3]) for r in repairs.runs} == {
        (g.joint, g.first, g.last) for g in glitches
    }
    # the repaired frames are back near the true motion (interpolated across 1-3 frames) ...
    err = np.linalg.norm(clean.joint_pos_w - walk.joint_pos_w, axis=-1)
    assert err.max() < 0.02
    # ... and every other frame is the glitched input's, bit for bit
    assert np.array_equal(clean.joint_pos_w[~injected], glitched.joint_pos_w[~injected])
    assert np.array_equal(clean.joint_quat_w[~injected], glitched.joint_quat_w[~injected])


def test_a_root_jump_moves_the_whole_body_back(walk):
    """The root's position channel jumping 80 cm for one frame (24 m/s, the skeleton with it)."""
    q, off = local_pose(walk)
    off[70, 0] += [0.8, 0.0, 0.0]
    clean, repairs = clean_source(_with_local(walk, q, off))
    assert repairs.runs == [("Hips", "position", 70, 70)]
    np.testing.assert_allclose(clean.joint_pos_w[70], walk.joint_pos_w[70], atol=0.01)


def test_clean_motion_is_returned_untouched(walk):
    clean, repairs = clean_source(walk)
    assert clean is walk and repairs.figures()["source_repaired_frames"] == 0
    # a fast rotation that does not come back (a quarter turn of the head in one frame) stays
    q, off = local_pose(walk)
    head = walk.index("Head")
    q[40:, head] = Q.mul(q[40:, head], Q.from_axis_angle(np.array([0.0, 0.0, np.pi / 2])))
    turned = _with_local(walk, q, off)
    assert clean_source(turned)[0] is turned
    # with repair off, a glitch stays as well
    glitched, _ = glitch(walk, seed=1)
    assert clean_source(glitched, SourceCleanParams(repair=False))[0] is glitched


@pytest.mark.skipif(
    lafan1_folder() is None, reason="real LAFAN1 clips (../shared/lafan1) not present"
)
@pytest.mark.parametrize("name", LAFAN1_CLIPS)
def test_real_clips_need_no_repair_and_their_glitches_are_all_found(name):
    human = read_motion(lafan1_folder() / f"{name}.bvh", name)
    clean, repairs = clean_source(human)
    assert clean is human and not repairs.runs
    glitched, glitches = glitch(human, seed=0)
    _, repairs = clean_source(glitched)
    found = {(r[0], r[2], r[3]) for r in repairs.runs}
    assert found == {(g.joint, g.first, g.last) for g in glitches}
