"""Per-frame figures of the viewer (motionlib/viewer/metrics.py) on clips whose figures are known
(tests/fixtures/viewer.py), worst windows, plot downsampling, the bundled targets."""

from __future__ import annotations

import numpy as np
import pytest

from stubborn.motionlib.viewer import (
    FrameMetricParams,
    FrameMetrics,
    frame_metrics,
    load_targets,
    worst_windows,
)
from stubborn.motionlib.viewer.metrics import downsample_max
from tests.fixtures import viewer as V


@pytest.fixture(scope="module")
def clips():
    return V.clips()


def metrics(clip, **params):
    _, _, _, pos, quat, kp, boxes = clip
    return frame_metrics(
        pos, quat, kp, V.NAMES, "lafan1-bvh", boxes, V.FPS, FrameMetricParams(**params)
    )


def test_keypoint_error_is_the_mean_distance_to_the_matched_bodies(clips):
    m = metrics(clips["knees"])
    # two of the four body keypoints (toes name no body) are KNEE_OFFSET off on KNEE_OFF
    expect = np.zeros(V.T)
    expect[V.KNEE_OFF] = 1e3 * V.KNEE_OFFSET * 2 / 4
    np.testing.assert_allclose(m.keypoint_err_mm, expect, atol=1e-3)
    assert not m.foot_slide_cm_s.any() and not m.penetration_mm.any()


def test_keypoint_error_is_nan_without_a_skeleton(clips):
    _, _, _, pos, quat, _, _ = clips["knees"]
    m = frame_metrics(pos, quat, None, (), "lafan1-bvh", [], V.FPS)
    assert np.isnan(m.keypoint_err_mm).all()


def test_foot_slide_counts_planted_feet_only(clips):
    m = metrics(clips["glide"])
    # the robot's feet glide at GLIDE_SPEED under a still source foot: planted, sliding
    np.testing.assert_allclose(m.foot_slide_cm_s, 100 * V.GLIDE_SPEED, rtol=1e-4)
    # a foot lifted higher than plant_height above the floor is not planted
    assert not metrics(clips["glide"], plant_height=0.001).foot_slide_cm_s.any()
    # a source foot moving along with the robot's is not planted either
    root, quat, joints, pos, bquat, kp, boxes = clips["glide"]
    moving = kp + (np.arange(V.T) / V.FPS * V.GLIDE_SPEED)[:, None, None] * [1.0, 0.0, 0.0] * 5
    m = frame_metrics(pos, bquat, moving, V.NAMES, "lafan1-bvh", boxes, V.FPS)
    assert not m.foot_slide_cm_s.any()


def test_penetration_is_measured_from_the_box_top_where_the_box_counts(clips):
    m = metrics(clips["box"])
    # the default pose's soles clear the ground by 3 mm; sunk SINK m into the box on SUNK
    assert m.penetration_mm[: V.SUNK.start].max() == 0.0
    np.testing.assert_allclose(m.penetration_mm[V.SUNK], 1e3 * V.SINK - 3.0, atol=0.1)
    # the same frames are no penetration at all once the box does not count (far from its
    # segments): the robot stands in the air
    root, quat, joints, pos, bquat, kp, boxes = clips["box"]
    far = [{**boxes[0], "segments": [[10 * V.T, 11 * V.T]]}]
    assert not frame_metrics(pos, bquat, kp, V.NAMES, "lafan1-bvh", far, V.FPS).penetration_mm.any()


def test_worst_windows_are_the_largest_non_overlapping_means():
    x = np.zeros(500)
    x[100:110] = 400.0  # the worst second
    x[300:350] = 60.0  # a long moderate one
    nothing = np.zeros(500)
    m = FrameMetrics(x, nothing, nothing)
    targets = load_targets().frame
    windows = worst_windows(m, targets, 50.0, FrameMetricParams(window=1.0, windows=3))
    assert all(w.metric == "keypoint_err_mm" for w in windows)  # zeros give no window
    starts = sorted((w.start, w.stop) for w in windows)
    for (_, a1), (b0, _) in zip(starts, starts[1:]):
        assert a1 <= b0  # no overlap
    best = windows[0]
    assert best.start <= 100 and best.stop >= 110 and best.stop - best.start == 50
    assert best.mean == pytest.approx(400.0 * 10 / 50)
    assert best.ratio == pytest.approx(best.mean / targets.keypoint_err_mm)
    assert any(w.start == 300 and w.mean == pytest.approx(60.0) for w in windows)


def test_downsampling_keeps_the_peaks():
    x = np.zeros(10_000)
    x[1234] = 7.0
    x[:100] = np.nan  # a whole bin without values
    frames, peak = downsample_max(x, 100)
    assert len(frames) == 100 and frames[1] == 100
    assert peak[12] == 7.0 and np.isnan(peak[0]) and np.nanmax(peak) == 7.0


def test_bundled_targets():
    t = load_targets()
    keys = {c.key for c in t.clip}
    assert {"keypoint_err_mean_mm", "floor_penetration_max_mm", "foot_slide_mean_cm_s"} <= keys
    assert {c.key for c in t.eval} == {"mpbpe_mm", "mpjpe_mrad"}
    kp = next(c for c in t.clip if c.key == "keypoint_err_mean_mm")
    assert kp.over(kp.max + 1) and not kp.over(kp.max) and not kp.over(None)
    assert t.frame.keypoint_err_mm > 0 and t.frame.penetration_mm > 0


def test_malformed_targets_are_an_error(tmp_path):
    bad = tmp_path / "viewer.toml"
    bad.write_text('[[clip]]\nkey = "x"\n')
    with pytest.raises(ValueError, match="viewer.toml: malformed"):
        load_targets(bad)
