"""Worst windows of a per-frame figure and their flat keys in a clip's quality (motionlib/windows.py)."""

from __future__ import annotations

import json

import numpy as np

from stubborn.motionlib.windows import (
    is_window_key,
    longest_run,
    longest_stretch,
    stored_windows,
    window_keys,
    worst_windows,
)


def test_worst_windows_are_the_largest_non_overlapping_means():
    x = np.ones(300)
    x[100:150] = 10.0  # the worst 50 frames
    x[250:270] = 5.0
    x[20:30] = np.nan  # no value there: left out of the means
    windows = worst_windows(x, 50, 3)
    assert [w[:2] for w in windows[:2]] == [(100, 150), (220, 270)]  # ties: the first
    assert windows[0][2] == 10.0 and windows[1][2] == (20 * 5 + 30) / 50
    starts = sorted(w[0] for w in windows)
    assert all(b - a >= 50 for a, b in zip(starts, starts[1:]))
    # a figure that is 0 everywhere has no window; a clip shorter than a window has one window
    assert worst_windows(np.zeros(300), 50, 3) == []
    assert worst_windows(np.full(20, 2.0), 50, 3) == [(0, 20, 2.0)]


def test_window_keys_are_floats_that_read_back():
    windows = [(10.0, 15.0, 80.5), (30.0, 35.0, 60.0)]
    keys = window_keys("keypoint_err_mm", windows)
    assert keys["worst_keypoint_err_mm_1_start_s"] == 10.0 and len(keys) == 6
    assert all(isinstance(v, float) and is_window_key(k) for k, v in keys.items())
    # what the writer stores ({k: float(v)}, JSON) and every reader loads as floats
    quality = json.loads(json.dumps({"keypoint_err_mean_mm": 41.0, **keys}))
    assert stored_windows(quality) == {"keypoint_err_mm": windows}
    assert not is_window_key("keypoint_err_mean_mm")
    assert stored_windows({"keypoint_err_mean_mm": 41.0}) == {}  # a library stored before


def test_longest_run_is_the_first_of_the_longest():
    assert longest_run(np.array([1, 1, 0, 1, 1, 1, 0, 1, 1, 1], bool)) == (3, 3)
    assert longest_run(np.ones(4, bool)) == (0, 4)
    assert longest_run(np.zeros(4, bool)) == (0, 0) and longest_run(np.zeros(0, bool)) == (0, 0)


def test_longest_stretch_above_a_multiple_of_the_median():
    x = np.full(100, 50.0)  # median 50 mm: above 2x means above 100
    x[10:15] = 150.0  # a short excursion
    x[40:60] = 120.0  # the robot lagging for 20 frames ...
    x[50] = np.nan  # ... a frame without a value splits it
    x[70:78] = 100.0  # exactly 2x is not above
    assert longest_stretch(x, 2.0) == (40, 10)
    x[50] = 101.0
    assert longest_stretch(x, 2.0) == (40, 20)
    assert longest_stretch(x, 3.0) == (0, 0)  # nothing above 150
    assert longest_stretch(np.full(5, np.nan), 2.0) == (0, 0)
