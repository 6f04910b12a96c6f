"""`SourceRange`: which source frames a ``--start`` / ``--end`` keeps, and what it refuses."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from stubborn.retarget.io import HumanMotion, MotionFileError, SourceRange


def _motion(frames: int, fps: float) -> HumanMotion:
    t = np.arange(frames, dtype=float)
    pos = np.zeros((frames, 2, 3))
    pos[:, 0, 0] = t  # frame index in x: the kept frames can be read off
    quat = np.tile([1.0, 0, 0, 0], (frames, 2, 1))
    return HumanMotion(
        "clip", "clip.bvh", "bvh", fps, ["a", "b"], np.array([-1, 0]), pos, quat, np.zeros((2, 3))
    )


def test_the_kept_frames_are_those_whose_time_is_in_the_range():
    human = SourceRange(1.0, 2.0).crop(_motion(120, 30.0))
    idx = human.joint_pos_w[:, 0, 0]
    assert idx[0] == 30 and idx[-1] == 60 and np.all(np.diff(idx) == 1)
    assert human.source_range_s == (1.0, 2.0) and human.name == "clip"  # the caller names it


def test_no_end_keeps_the_last_frame_and_whole_is_a_no_op():
    human = _motion(100, 50.0)
    assert SourceRange().crop(human) is human and SourceRange().suffix() == ""
    tail = SourceRange(1.5).crop(human)
    assert tail.joint_pos_w[0, 0, 0] == 75 and tail.joint_pos_w[-1, 0, 0] == 99
    assert SourceRange(1.5).suffix() == "_1.5s-end" and SourceRange(10, 30).suffix() == "_10-30s"


@given(
    frames=st.integers(3, 400),
    fps=st.sampled_from([24.0, 30.0, 50.0, 60.0, 120.0]),
    a=st.floats(0, 1),
    b=st.floats(0, 1),
)
def test_crop_property(frames, fps, a, b):
    """Every kept frame's time lies in [start, end] (to 1e-6 s), none outside is kept that lies in
    it, and what is recorded is the kept frames' first and last time; a range that holds fewer
    than 2 frames is refused."""
    duration = (frames - 1) / fps
    start, end = sorted((a * duration, b * duration))
    if end - start < 1e-3:
        return  # SourceRange refuses an empty range itself (test_bad_ranges_say_what_to_do)
    k = np.arange(frames)  # frame indices; a frame within 1e-6 of a frame of the range counts
    inside = np.count_nonzero((k >= start * fps - 1e-6) & (k <= end * fps + 1e-6))
    if inside < 2:
        with pytest.raises(MotionFileError, match="fewer than 2 frames"):
            SourceRange(start, end).crop(_motion(frames, fps))
        return
    human = SourceRange(start, end).crop(_motion(frames, fps))
    t = human.joint_pos_w[:, 0, 0] / fps
    assert t[0] >= start - 1e-6 and t[-1] <= end + 1e-6
    assert t[0] - 1 / fps < start + 1e-6 and t[-1] + 1 / fps > end - 1e-6
    assert human.source_range_s == pytest.approx((t[0], t[-1]))


def test_bad_ranges_say_what_to_do():
    with pytest.raises(ValueError, match="--end must be"):
        SourceRange(3.0, 2.0)
    with pytest.raises(ValueError, match="--start must be"):
        SourceRange(-1.0)
    with pytest.raises(MotionFileError, match="past its end"):
        SourceRange(0.0, 5.0).crop(_motion(60, 30.0))
    with pytest.raises(MotionFileError, match="fewer than 2 frames"):
        SourceRange(1.95).crop(_motion(60, 30.0))
