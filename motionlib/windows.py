"""A clip's worst windows of a per-frame figure, its longest stretch above a multiple of its
median, and how its stored quality report holds them.

Worst windows: the `count` non-overlapping windows of `n` frames with the largest mean of a
per-frame figure (frames without a value left out of the mean), found greedily, worst first; a
window whose mean is not above 0 is none (a clip that never penetrates has no penetration window).

Longest stretch: the longest run of consecutive frames whose figure is above `factor` x the
clip's median of it (frames without a value end a run): how long the robot stays off the human
before it rejoins, where a mean or a percentile says only how far.

Storage: `clips/quality` is one JSON object of floats per clip, read as `{name: float}` and
written as `{k: float(v)}` by every version of the library code. The windows go into it as
flattened float keys, `worst_<figure>_<rank>_start_s`, `..._end_s`, `..._value` (rank 1 the
worst; seconds from the clip's first frame), so that old readers, and old writers appending to
a library, keep working: a nested JSON value would break `float(v)`, a new clip column the
readers' schema checks.
"""

from __future__ import annotations

import re

import numpy as np

FIGURES = {  # the per-frame figures windows are found on, and how they are shown
    "keypoint_err_mm": "keypoint error (mm)",
    "foot_slide_cm_s": "foot slide (cm/s)",
    "penetration_mm": "penetration (mm)",
}
FIELDS = ("start_s", "end_s", "value")
_KEY = re.compile(r"^worst_(?P<figure>.+)_(?P<rank>\d+)_(?P<field>start_s|end_s|value)$")


def worst_windows(x: np.ndarray, n: int, count: int) -> list[tuple[int, int, float]]:
    """(first frame, stop frame, mean) of the worst windows of x (T,) (NaN: no value), n frames
    long (at most T), worst first."""
    T = len(x)
    n = max(1, min(T, n))
    valid = np.isfinite(x)
    sums = np.concatenate([[0.0], np.cumsum(np.where(valid, x, 0.0))])
    counts = np.concatenate([[0], np.cumsum(valid)])
    num, cnt = sums[n:] - sums[:-n], counts[n:] - counts[:-n]
    mean = np.where(cnt > 0, num / np.maximum(cnt, 1), -np.inf)  # (T - n + 1,) by first frame
    out = []
    for _ in range(count):
        s = int(np.argmax(mean)) if len(mean) else 0
        if not len(mean) or not np.isfinite(mean[s]) or mean[s] <= 0.0:
            break
        out.append((s, s + n, float(mean[s])))
        mean[max(0, s - n + 1) : s + n] = -np.inf  # no overlap with the chosen window
    return out


def longest_run(mask: np.ndarray) -> tuple[int, int]:
    """(first frame, length) of the longest run of True in mask (T,) bool, the first of equal
    ones; (0, 0) when there is none."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    edges = np.flatnonzero(m[1:] != m[:-1])  # alternating run starts and stops
    if not len(edges):
        return 0, 0
    starts, stops = edges[::2], edges[1::2]
    k = int(np.argmax(stops - starts))
    return int(starts[k]), int(stops[k] - starts[k])


def longest_stretch(x: np.ndarray, factor: float) -> tuple[int, int]:
    """(first frame, length) of the longest stretch of x (T,) (NaN: no value) above factor x its
    median (module docstring); (0, 0) for a clip without values."""
    valid = np.isfinite(x)
    if not valid.any():
        return 0, 0
    median = float(np.median(x[valid]))
    return longest_run(valid & (np.where(valid, x, -np.inf) > factor * median))


def window_keys(figure: str, windows: list[tuple[float, float, float]]) -> dict[str, float]:
    """The quality keys (module docstring) of `figure`'s windows (start s, end s, value)."""
    return {
        f"worst_{figure}_{rank}_{name}": float(v)
        for rank, window in enumerate(windows, start=1)
        for name, v in zip(FIELDS, window)
    }


def is_window_key(key: str) -> bool:
    return _KEY.match(key) is not None


def stored_windows(quality: dict) -> dict[str, list[tuple[float, float, float]]]:
    """figure -> its windows (start s, end s, value), worst first, from a clip's stored quality;
    empty for a clip stored without them."""
    found: dict[str, dict[int, dict[str, float]]] = {}
    for key, v in quality.items():
        m = _KEY.match(key)
        if m:
            found.setdefault(m["figure"], {}).setdefault(int(m["rank"]), {})[m["field"]] = v
    return {
        figure: [tuple(ranks[r][f] for f in FIELDS) for r in sorted(ranks) if len(ranks[r]) == 3]
        for figure, ranks in found.items()
    }
