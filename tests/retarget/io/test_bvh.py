"""BVH reader/writer, forward kinematics, Y-up -> Z-up conversion and the synthetic LAFAN1 walk."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from stubborn.motionlib import quat as Q
from stubborn.retarget.io import MotionFileError
from stubborn.retarget.io.bvh import (
    LAFAN1_JOINT_NAMES,
    POSITION_CHANNELS,
    ROTATION_CHANNELS,
    Y_UP_TO_Z_UP,
    BvhClip,
    bvh_fk,
    format_bvh,
    parse_bvh,
    parse_bvh_text,
    to_human_motion,
    write_bvh,
    write_clip,
)
from tests.fixtures.synthetic import ANKLE_HEIGHT, TOE_HEIGHT, make_lafan1_walk

SAMPLE = Path(__file__).resolve().parents[3] / "data" / "sample_walk.bvh"
ALL_CHANNELS = POSITION_CHANNELS + ROTATION_CHANNELS


# ----------------------------------------------------------------------------------------
# An independent, slow reference: one frame at a time, 4x4 matrices, elementary rotations.


def _elementary(axis: str, degrees: float) -> np.ndarray:
    c, s = np.cos(np.deg2rad(degrees)), np.sin(np.deg2rad(degrees))
    return {
        "X": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "Y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "Z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def reference_fk(parents, offsets, channels, motion):
    """(T, J, 3) positions and (T, J, 3, 3) world rotations, frame by frame."""
    T, J = len(motion), len(parents)
    pos, rot = np.zeros((T, J, 3)), np.zeros((T, J, 3, 3))
    for t in range(T):
        column, world = 0, [None] * J
        for j in range(J):
            local = np.eye(4)
            local[:3, 3] = offsets[j]
            for name in channels[j]:
                value = motion[t, column]
                column += 1
                if name.endswith("rotation"):
                    local[:3, :3] = local[:3, :3] @ _elementary(name[0], value)
                else:
                    local[:3, 3]["XYZ".index(name[0])] = value
            world[j] = local if parents[j] < 0 else world[parents[j]] @ local
            pos[t, j], rot[t, j] = world[j][:3, 3], world[j][:3, :3]
    return pos, rot


def assert_fk_matches_reference(clip: BvhClip, parents, offsets, channels, motion) -> None:
    pos, quat = bvh_fk(clip)
    ref_pos, ref_rot = reference_fk(parents, offsets, channels, motion)
    np.testing.assert_allclose(pos, ref_pos, atol=1e-8 * (1.0 + np.abs(ref_pos).max()))
    np.testing.assert_allclose(Q.to_matrix(quat), ref_rot, atol=1e-9)


# ----------------------------------------------------------------------------------------
# Hand-computed forward kinematics

CHAIN = """HIERARCHY
ROOT root
{
  OFFSET 100 100 100
  CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
  JOINT a
  {
    OFFSET 10 0 0
    CHANNELS 3 Zrotation Yrotation Xrotation
    JOINT b
    {
      OFFSET 5 0 0
      CHANNELS 3 Xrotation Zrotation Yrotation
      End Site
      {
        OFFSET 2 0 0
      }
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.033333
1 2 3 90 0 0 0 90 0 0 0 0
1 2 3 0 0 0 0 0 0 90 90 0
"""


def test_fk_hand_computed_chain():
    clip = parse_bvh_text(CHAIN)
    pos, quat = bvh_fk(clip)
    # Frame 0: root at its channels (1, 2, 3); Rz(90) maps x -> y, so a = root + (0, 10, 0);
    # a turns Ry(90) (x -> -z), so b = a + Rz(90) Ry(90) (5, 0, 0) = a + (0, 0, -5).
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [1, 12, 3], [1, 12, -2]], atol=1e-12)
    # Frame 1: b's channels are X then Z: R = Rx(90) Rz(90) maps b's x axis to +z (intrinsic order).
    np.testing.assert_allclose(pos[1], [[1, 2, 3], [11, 2, 3], [16, 2, 3]], atol=1e-12)
    np.testing.assert_allclose(Q.rotate(quat[1, 2], np.array([1.0, 0, 0])), [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(
        Q.to_matrix(quat[0, 1]), _elementary("Z", 90) @ _elementary("Y", 90), atol=1e-12
    )


def test_root_offset_is_replaced_not_added():
    clip = parse_bvh_text(CHAIN)
    pos, _ = bvh_fk(clip)
    np.testing.assert_allclose(
        pos[:, 0], clip.motion[:, :3]
    )  # the OFFSET (100, 100, 100) is not added
    walk = make_lafan1_walk(seconds=1.0)
    np.testing.assert_allclose(
        bvh_fk(walk)[0][0, 0], walk.offsets[0], atol=1e-9
    )  # LAFAN1: OFFSET = frame 0


def test_end_site_and_channels_parsed():
    clip = parse_bvh_text(CHAIN)
    assert clip.joint_names == ["root", "a", "b"]
    assert clip.parents.tolist() == [-1, 0, 1]
    assert clip.channels[2] == ("Xrotation", "Zrotation", "Yrotation")
    np.testing.assert_array_equal(clip.end_sites[2], [2, 0, 0])
    assert clip.motion.shape == (2, 12) and clip.frame_time == pytest.approx(0.033333)


# ----------------------------------------------------------------------------------------
# Write -> parse round trips (files and random hierarchies)


def test_round_trip_file(tmp_path):
    walk = make_lafan1_walk(seconds=1.0)
    out = tmp_path / "walk.bvh"
    write_clip(out, walk)
    back = parse_bvh(out)
    assert back.joint_names == list(LAFAN1_JOINT_NAMES) and back.channels == walk.channels
    np.testing.assert_array_equal(back.parents, walk.parents)
    np.testing.assert_allclose(back.motion, walk.motion, atol=5e-7)
    np.testing.assert_allclose(back.offsets, walk.offsets, atol=5e-7)
    np.testing.assert_allclose(bvh_fk(back)[0], bvh_fk(walk)[0], atol=1e-4)
    assert sorted(back.end_sites) == sorted(walk.end_sites)
    assert not list(tmp_path.glob(".*.tmp"))  # the atomic write left no temp file


def test_write_rejects_joints_out_of_depth_first_order(tmp_path):
    with pytest.raises(ValueError, match="depth-first"):
        # c's parent a is neither b (j-1) nor an ancestor of b: the text order would differ.
        write_bvh(
            tmp_path / "x.bvh",
            list("rabc"),
            [-1, 0, 0, 1],
            np.zeros((4, 3)),
            [()] * 4,
            0.1,
            np.zeros((1, 0)),
        )


@st.composite
def skeletons(draw):
    """A random tree in depth-first order, random channel sets/orders, offsets and motion."""
    J = draw(st.integers(1, 6))
    parents = [-1]
    for j in range(1, J):
        chain, a = [], j - 1
        while a >= 0:  # j's parent is j-1 or one of its ancestors (depth-first order)
            chain.append(a)
            a = parents[a]
        parents.append(draw(st.sampled_from(chain)))
    prefix = draw(st.sampled_from(["joint", "Bone_", "mixamorig:L", "j.", "X"]))
    names = [f"{prefix}{j}" for j in range(J)]
    channels = []
    for _ in range(J):
        if draw(st.booleans()):
            channels.append(tuple(draw(st.permutations(ALL_CHANNELS))))
        else:
            channels.append(
                tuple(
                    draw(
                        st.lists(st.sampled_from(ALL_CHANNELS), min_size=3, max_size=3, unique=True)
                    )
                )
            )
    milli = st.integers(-360_000, 360_000)  # values with 3 decimals survive "%.6f" exactly
    offsets = np.array(draw(st.lists(milli, min_size=3 * J, max_size=3 * J))).reshape(J, 3) / 1000.0
    T = draw(st.integers(1, 4))
    C = sum(len(c) for c in channels)
    motion = np.array(draw(st.lists(milli, min_size=T * C, max_size=T * C))).reshape(T, C) / 1000.0
    leaves = sorted(set(range(J)) - set(parents))
    end_sites = {j: offsets[j] * 0.5 for j in leaves if draw(st.booleans())}
    frame_time = draw(st.sampled_from([1 / 30, 1 / 60, 0.008333, 0.04]))
    return names, np.array(parents), offsets, channels, frame_time, motion, end_sites


def _mangle_whitespace(text: str, rng: random.Random) -> str:
    """Same tokens, random tabs/spaces between and around them, LF or CRLF line ends."""
    gaps = [" ", "\t", "  ", " \t ", "\t\t"]
    end = rng.choice(["\n", "\r\n"])
    lines = []
    for line in text.splitlines():
        words = line.split()
        body = "".join(w + rng.choice(gaps) for w in words[:-1]) + (words[-1] if words else "")
        lines.append(rng.choice(["", "\t", "  ", " \t"]) + body + rng.choice(["", " ", "\t"]))
    return end.join(lines) + end


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(skeleton=skeletons(), seed=st.integers(0, 2**32 - 1))
def test_round_trip_random_hierarchies(skeleton, seed):
    names, parents, offsets, channels, frame_time, motion, end_sites = skeleton
    text = format_bvh(names, parents, offsets, channels, frame_time, motion, end_sites=end_sites)
    clip = parse_bvh_text(_mangle_whitespace(text, random.Random(seed)))
    assert clip.joint_names == names and clip.channels == channels
    np.testing.assert_array_equal(clip.parents, parents)
    np.testing.assert_array_equal(clip.offsets, offsets)
    np.testing.assert_array_equal(clip.motion, motion)
    assert sorted(clip.end_sites) == sorted(end_sites)
    assert clip.frame_time == pytest.approx(frame_time, abs=5e-7)
    assert_fk_matches_reference(clip, parents, offsets, channels, motion)


# ----------------------------------------------------------------------------------------
# Y-up centimetres -> Z-up metres


def test_y_up_to_z_up_is_a_rotation():
    C = Y_UP_TO_Z_UP
    np.testing.assert_allclose(C @ C.T, np.eye(3))
    assert np.linalg.det(C) == pytest.approx(1.0)  # handedness kept
    np.testing.assert_allclose(C @ [0, 1, 0], [0, 0, 1])  # up in Y goes up in Z
    np.testing.assert_allclose(C @ [1, 0, 0], [1, 0, 0])
    np.testing.assert_allclose(C @ [0, 0, 1], [0, -1, 0])


def test_to_human_motion_conversion():
    clip = make_lafan1_walk(seconds=1.0)
    clip.frame_time = 0.033333  # as LAFAN1 files store it
    hm = to_human_motion(clip, name="walk")
    pos, _ = bvh_fk(clip)
    np.testing.assert_allclose(hm.joint_pos_w, pos @ Y_UP_TO_Z_UP.T / 100.0)
    assert hm.source_format == "lafan1-bvh" and hm.fps == 30.0 and hm.name == "walk"
    assert hm.joint_pos_w.shape == (clip.num_frames, 22, 3) and hm.joint_quat_w.shape == (
        clip.num_frames,
        22,
        4,
    )
    head, toe = hm.index("Head"), hm.index("LeftToe")
    assert 1.55 < hm.joint_pos_w[0, head, 2] < 1.65  # Z is up, metres
    assert hm.joint_pos_w[:, toe, 2].min() == pytest.approx(TOE_HEIGHT / 100.0, abs=2e-3)
    # Converted orientations and rest offsets compose like the file's did.
    for j, p in enumerate(hm.parents):
        if p >= 0:
            expected = hm.joint_pos_w[:, p] + Q.rotate(hm.joint_quat_w[:, p], hm.rest_offsets[j])
            np.testing.assert_allclose(hm.joint_pos_w[:, j], expected, atol=1e-9)


def test_to_human_motion_zero_rotations_are_identity_and_generic_format():
    clip = parse_bvh_text(CHAIN)
    clip.motion[:, 3:] = 0.0
    hm = to_human_motion(clip)
    assert hm.source_format == "bvh" and hm.name == "<string>"
    np.testing.assert_allclose(np.abs(hm.joint_quat_w[..., 0]), 1.0, atol=1e-12)
    np.testing.assert_allclose(hm.joint_pos_w[0, 1], [0.11, -0.03, 0.02])  # (11, 2, 3) cm Y-up


# ----------------------------------------------------------------------------------------
# Bad input: every case names the problem and where


def _valid_lines() -> list[str]:
    return CHAIN.splitlines()


def _with(lines: list[str], index: int, new: str | None) -> str:
    lines = list(lines)
    if new is None:
        del lines[index]
    else:
        lines[index] = new
    return "\n".join(lines) + "\n"


L = _valid_lines()
ROW0 = L.index("1 2 3 90 0 0 0 90 0 0 0 0")  # 0-based index of frame 0's line
BAD_INPUTS = {
    # name: (text, problem words, frame, line)
    "empty": ("", "not a BVH file", None, None),
    "not bvh": ("name,x,y\nfoo,1,2\n", "not a BVH file", None, 1),
    "truncated in hierarchy": ("\n".join(L[:12]), "truncated", None, None),
    "no motion": ("\n".join(L[: L.index("MOTION")]), "no MOTION", None, None),
    "no frame time": ("\n".join(L[: L.index("MOTION") + 2]), "Frame Time", None, None),
    "truncated row": ("\n".join(L[:-1] + [L[-1][:9]]), "truncated", 1, ROW0 + 2),
    "missing row": ("\n".join(L[:-1]), "says 2 but 1 frame lines", None, None),
    "extra row": ("\n".join(L + [L[-1]]), "says 2 but 3 frame lines", None, None),
    "row too long": (_with(L, ROW0, L[ROW0] + " 7"), "13 numbers", 0, ROW0 + 1),
    "row too short": (_with(L, ROW0, L[ROW0][:-2]), "11 numbers", 0, ROW0 + 1),
    "nan": (_with(L, ROW0 + 1, L[ROW0 + 1].replace("90 90", "90 nan")), "non-finite", 1, ROW0 + 2),
    "inf": (
        _with(L, ROW0, "1 2 3 inf 0 0 0 90 0 0 0 0"),
        "non-finite value inf in root Zrotation",
        0,
        ROW0 + 1,
    ),
    "not a number": (
        _with(L, ROW0 + 1, L[ROW0 + 1].replace("90 90", "90 abc")),
        "'abc' is not a number",
        1,
        ROW0 + 2,
    ),
    "zero frames": (
        "\n".join(L[: ROW0 - 2] + ["Frames: 0", "Frame Time: 0.033333"]),
        "zero frames",
        None,
        ROW0 - 1,
    ),
    "unknown channel": (
        _with(L, 8, "CHANNELS 3 Zrotation Wrotation Xrotation"),
        "unknown channel 'Wrot",
        None,
        9,
    ),
    "missing brace": (_with(L, L.index("MOTION") - 1, None), "unbalanced braces", None, None),
    "extra brace": (
        _with(L, L.index("MOTION"), "}\nMOTION"),
        "unbalanced braces",
        None,
        L.index("MOTION") + 1,
    ),
    "bad frame time": (_with(L, ROW0 - 1, "Frame Time: 0"), "positive", None, ROW0),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_input_raises_motion_file_error(case):
    text, words, frame, line = BAD_INPUTS[case]
    with pytest.raises(MotionFileError) as info:
        parse_bvh_text(text, path="clip.bvh")
    err = info.value
    assert words in str(err) and str(err).startswith("clip.bvh")
    assert err.frame == frame
    if line is not None:
        assert err.line == line and f"line {line}" in str(err)
    if frame is not None:
        assert f"frame {frame}" in str(err)


def test_missing_file_raises_motion_file_error(tmp_path):
    with pytest.raises(MotionFileError, match="cannot read"):
        parse_bvh(tmp_path / "absent.bvh")


def test_crlf_and_tabs_parse_like_lf():
    crlf = CHAIN.replace("\n", "\r\n").replace("  ", "\t")
    a, b = parse_bvh_text(CHAIN), parse_bvh_text(crlf)
    np.testing.assert_array_equal(a.motion, b.motion)
    np.testing.assert_array_equal(a.offsets, b.offsets)


def test_parse_lafan1_sized_clip():
    """About 15k frames x 69 floats (the longest LAFAN1 clips) parse whole; speed is in benchmarks/."""
    walk = make_lafan1_walk(seconds=4.0)
    text = format_bvh(
        walk.joint_names, walk.parents, walk.offsets, walk.channels, walk.frame_time, walk.motion
    )
    header, rows = text.split("MOTION\n")
    data = rows.split("\n", 2)[2]  # drop the Frames: and Frame Time: lines
    repeats = 125  # 120 frames each: 15,000 frames
    text = (
        f"{header}MOTION\nFrames: {walk.num_frames * repeats}\nFrame Time: 0.033333\n"
        + data * repeats
    )
    clip = parse_bvh_text(text)
    assert clip.motion.shape == (15_000, 69)
    np.testing.assert_allclose(clip.motion[-walk.num_frames :], walk.motion, atol=1e-6)


# ----------------------------------------------------------------------------------------
# The synthetic LAFAN1 walk


@pytest.fixture(scope="module")
def walk_fk():
    walk = make_lafan1_walk(seconds=4.0, fps=30.0, seed=0)
    pos, quat = bvh_fk(walk)
    return walk, pos, quat


def _joint(walk: BvhClip, name: str) -> int:
    return walk.joint_names.index(name)


def test_walk_shape_and_skeleton(walk_fk):
    walk, _, _ = walk_fk
    assert walk.joint_names == list(LAFAN1_JOINT_NAMES) and walk.motion.shape == (120, 69)
    assert walk.channels[0] == (
        "Xposition",
        "Yposition",
        "Zposition",
        "Zrotation",
        "Yrotation",
        "Xrotation",
    )
    assert all(c == ("Zrotation", "Yrotation", "Xrotation") for c in walk.channels[1:])
    # LAFAN1's bone lengths (docs/REFERENCES.md, LAFAN1).
    expected = {
        "LeftLeg": 43.5,
        "LeftFoot": 42.37,
        "LeftToe": 17.3,
        "LeftForeArm": 33.0,
        "LeftHand": 25.2,
    }
    lengths = {name: np.linalg.norm(walk.offsets[_joint(walk, name)]) for name in expected}
    assert lengths == pytest.approx(expected)
    assert all(np.all(o == 0) for o in walk.end_sites.values())
    assert 88.0 < walk.offsets[0, 1] < 95.0  # Hips height, Y-up cm


def test_walk_is_upright_with_head_at_1_6_m(walk_fk):
    walk, pos, _ = walk_fk
    y = pos[..., 1]
    head, hips, neck = (_joint(walk, n) for n in ("Head", "Hips", "Neck"))
    assert 155.0 < y[0, head] < 165.0
    assert np.all(y[:, head] > y[:, neck]) and np.all(y[:, neck] > y[:, hips] + 50.0)
    trunk = pos[:, head] - pos[:, hips]
    assert np.all(
        trunk[:, 1] / np.linalg.norm(trunk, axis=1) > 0.98
    )  # spine within ~11 deg of vertical
    for side in ("Left", "Right"):
        assert np.all(
            y[:, _joint(walk, side + "Arm")] > y[:, _joint(walk, side + "Hand")] + 40.0
        )  # arms hang


def test_walk_feet_on_the_floor_without_sliding(walk_fk):
    walk, pos, _ = walk_fk
    for side in ("Left", "Right"):
        for joint, height in ((side + "Foot", ANKLE_HEIGHT), (side + "Toe", TOE_HEIGHT)):
            p = pos[:, _joint(walk, joint)]
            assert p[:, 1].min() == pytest.approx(height, abs=0.05)  # never below its floor height
            on_floor = p[:, 1] < height + 0.01
            both = on_floor[1:] & on_floor[:-1]
            speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / walk.frame_time
            assert both.sum() > 25  # it does stand on the floor for a good part of the clip
            assert speed[both].max() < 1.0, f"{joint} slides at {speed[both].max():.2f} cm/s"
    lowest = pos[..., 1].min(axis=1)
    assert np.all(lowest < TOE_HEIGHT + 0.5)  # some foot is always on the ground


def test_walk_moves_and_faces_along_plus_x(walk_fk):
    walk, pos, quat = walk_fk
    hips = pos[:, 0]
    speed = (hips[-1] - hips[0]) / (walk.num_frames - 1) / walk.frame_time
    assert 90.0 < speed[0] < 110.0 and abs(speed[2]) < 5.0  # about 1 m/s along +X
    forward = Q.rotate(quat[:, 0], np.array([0.0, 1.0, 0.0]))  # Hips local +Y is forward
    assert np.all(forward[:, 0] > 0.98)
    toe_ahead = pos[:, _joint(walk, "LeftToe"), 0] - pos[:, _joint(walk, "LeftFoot"), 0]
    assert np.all(toe_ahead > 5.0)


@pytest.mark.parametrize("seed", [1, 2])
def test_walk_other_seeds_are_valid(seed):
    walk = make_lafan1_walk(seconds=2.0, seed=seed)
    pos, _ = bvh_fk(walk)
    assert pos[..., 1].min() == pytest.approx(TOE_HEIGHT, abs=0.05)
    assert not np.allclose(walk.motion, make_lafan1_walk(seconds=2.0, seed=0).motion)


def test_committed_sample_matches_the_generator():
    sample = parse_bvh(SAMPLE)
    walk = make_lafan1_walk(seconds=4.0, fps=30.0, seed=0)
    np.testing.assert_allclose(
        sample.motion, walk.motion, atol=2e-6
    )  # 6 decimals, allowing last-digit drift
    np.testing.assert_allclose(bvh_fk(sample)[0], bvh_fk(walk)[0], atol=1e-4)


def test_bundled_sample_is_the_generators_default_walk(tmp_path):
    write_clip(tmp_path / "sample.bvh", make_lafan1_walk())
    assert (tmp_path / "sample.bvh").read_bytes() == SAMPLE.read_bytes()
