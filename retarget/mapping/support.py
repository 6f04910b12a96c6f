"""Support above the floor: where the human stands on something that is not in the data.

Motion capture records the actor, not the props: in LAFAN1's obstacles clips the actor stands
and climbs on boxes 0.45-1.4 m high. Retargeted onto a flat floor those frames become a
different motion (feet pulled down, or a robot standing in the air), so they are found here
and the feet are planted on the estimated surface instead.

A foot is *still and raised* on a frame where its heel (ankle) and toe joints both move slower
than `still_speed` horizontally and `still_vertical_speed` vertically, and the lower of the two
is more than `min_height` above its own planted height on the floor (`contacts.planted_height`),
and no other joint of the body (a knee, the pelvis, a hand: `body_low`) is lower than that foot:
a foot held still in the air while the actor kneels, sits or lies stands on nothing (a LAFAN1
ground routine on SMPL's proportions, kneeling with the feet 10-19 cm up, gave one 12 cm
"platform" of 3.5 x 7.2 m under 89% of its frames). Every run of such frames lasting
`min_still_time` or more is a support contact: its height is the median of that lowest point,
its footprint the horizontal extent of the foot's points, padded by `footprint_margin`, and cut
back where it overlaps a lower box's (`_trim_overlaps`).
Contacts of either foot at a similar height (`merge_height`) whose footprints lie within
`merge_gap` of each other are one box: an axis-aligned box standing on the floor, top at the
weighted mean height. Only the part of a box the feet touched is known, which is all that
planting needs.

Per frame and foot, the ground under the foot is the highest box top whose footprint holds the
foot (heel or toe point) and that the foot is not below (by more than `on_box_tolerance`); 0
(the floor) elsewhere. A box is an obstacle for the robot's whole body (the IK keeps every
collision geom out of it) only on the frames within `near_time` of a foot standing on it
(`Support.near`), and not where the scaled human skeleton itself is inside it (deeper than
`human_inside`, `human_clear`): its footprint is only where the feet were, and a box that was
never there (a raised foot read as a step, a footprint reaching past the box's edge) must not
push the robot around. Heights exist in two units: the human's (above the floor planted height,
for contact detection) and the scaled robot world's (for the planted targets).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation

from .bodymap import FEET


@dataclass(frozen=True)
class SupportParams:
    """Support-surface detection; heights and speeds in the human's metres (before scaling)."""

    enabled: bool = True  # False: every frame is on the floor (the behaviour before boxes)
    min_height: float = 0.10  # m a still foot's lowest joint must be above its floor height
    still_speed: float = 0.25  # m/s horizontal speed below which heel and toe count as still ...
    still_vertical_speed: float = 0.25  # m/s ... and this vertical speed (not mid-jump)
    min_still_time: float = 0.20  # s a still, raised run must last to be a support contact
    merge_height: float = 0.10  # m: contacts whose heights differ less than this ...
    merge_gap: float = 0.40  # m: ... and whose footprints are this close (horizontally) are one box
    footprint_margin: float = 0.05  # m (robot) padded around the foot points that touched a box
    on_box_tolerance: float = 0.05  # m: a foot over a box this far below its top is still on it
    flat_margin: float = 0.5  # s: frames this close to standing on a box are not flat ground
    near_time: float = 1.0  # s: a box is an obstacle to the robot this close to a foot on it
    human_inside: float = 0.03  # m (robot): ... unless a human joint is this deep inside it (a
    # joint centre lies this far inside the skin: a foot on the box top dips below the median)


@dataclass
class SupportBox:
    """An axis-aligned box on the floor, in the scaled robot world: footprint lo/hi (2,) m,
    top m; top_human: its height in the human's metres above the floor planted height;
    segments: (start, stop) source frames of the foot contacts that found it."""

    lo: np.ndarray
    hi: np.ndarray
    top: float
    top_human: float
    segments: list[tuple[int, int]]

    def solid(self, margin: float, depth: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """World corners lo, hi (3,) m of the box as an obstacle: the footprint less `margin`
        (what it was padded by: the solid part is where the feet stood), from `depth` below the
        floor to the top."""
        mid = 0.5 * (self.lo + self.hi)
        lo, hi = np.minimum(self.lo + margin, mid), np.maximum(self.hi - margin, mid)
        return np.array([*lo, -depth]), np.array([*hi, self.top])

    def to_dict(self) -> dict:
        return {
            "lo": [float(v) for v in self.lo],
            "hi": [float(v) for v in self.hi],
            "top": float(self.top),
            "top_human": float(self.top_human),
            "segments": [[int(a), int(b)] for a, b in self.segments],
        }


@dataclass
class Support:
    """What the rest of the retarget uses: boxes; per foot the ground height (T,) m in the robot
    world (`ground`, 0 on the floor) and the same in the human's metres above the floor planted
    height (`ground_human`); on_support (T,) bool: a foot stands on a box (within min_height of
    its top); flat_ground (T,) bool: no foot on a box within flat_margin; near (T, B) bool: box b
    is an obstacle on frame t (within near_time of a foot standing on it; `build_targets` then
    clears the frames where the scaled human is inside it, `human_clear`); margin: m the
    footprints are padded by (`SupportBox.solid`)."""

    boxes: list[SupportBox]
    ground: dict[str, np.ndarray]
    ground_human: dict[str, np.ndarray]
    on_support: np.ndarray
    flat_ground: np.ndarray
    near: np.ndarray
    margin: float = 0.0

    @classmethod
    def flat(cls, T: int) -> Support:
        zeros = {foot: np.zeros(T) for foot in FEET}
        none = np.zeros((T, 0), bool)
        return cls([], zeros, dict(zeros), np.zeros(T, bool), np.ones(T, bool), none)

    def segments(self) -> list[tuple[int, int]]:
        """(start, stop) frame runs that are not flat ground."""
        return _runs(~self.flat_ground, 1)


def _runs(mask: np.ndarray, min_len: int) -> list[tuple[int, int]]:
    """(start, stop) of every run of True in mask (T,) at least min_len long."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b - a >= min_len]


def _speed(p: np.ndarray, fps: float) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal and vertical speed (T,) m/s of a track (T, 3)."""
    if len(p) < 2:
        return np.zeros(len(p)), np.zeros(len(p))
    v = np.gradient(p, axis=0) * fps
    return np.linalg.norm(v[:, :2], axis=-1), np.abs(v[:, 2])


def _gap(lo_a, hi_a, lo_b, hi_b) -> float:
    """Horizontal distance (m) between two axis-aligned rectangles (0 when they overlap)."""
    d = np.maximum(0.0, np.maximum(lo_a - hi_b, lo_b - hi_a))
    return float(np.linalg.norm(d))


def estimate_support(
    human: dict[str, np.ndarray],
    scaled: dict[str, np.ndarray],
    planted: dict[str, float],
    scaled_planted: dict[str, float],
    fps: float,
    params: SupportParams = SupportParams(),
    body_low: np.ndarray | None = None,
) -> Support:
    """Boxes and per-frame ground heights (see the module docstring).

    human / scaled: "<foot>_heel" and "<foot>_toe" -> (T, 3) tracks, human m / scaled robot m;
    planted / scaled_planted: "heel", "toe" -> floor planted height of that joint, same units;
    body_low: (T,) human m, the height of the body's lowest joint other than the feet' (None:
    not checked).
    """
    T = len(next(iter(human.values())))
    if not params.enabled or T < 2:
        return Support.flat(T)
    rise = {
        f: np.minimum(*(human[f"{f}_{p}"][:, 2] - planted[p] for p in ("heel", "toe")))
        for f in FEET
    }
    rise_s = {
        f: np.minimum(*(scaled[f"{f}_{p}"][:, 2] - scaled_planted[p] for p in ("heel", "toe")))
        for f in FEET
    }
    min_len = max(1, int(round(params.min_still_time * fps)))
    contacts = []  # (foot, start, stop, top_human, top, lo, hi)
    for f in FEET:
        still = np.ones(T, bool)
        for p in ("heel", "toe"):
            h, v = _speed(human[f"{f}_{p}"], fps)
            still &= (h < params.still_speed) & (v < params.still_vertical_speed)
        if body_low is not None:  # the foot bears the body: nothing else is below it
            still &= body_low >= np.minimum(*(human[f"{f}_{p}"][:, 2] for p in ("heel", "toe")))
        for a, b in _runs(still & (rise[f] > params.min_height), min_len):
            xy = np.concatenate([scaled[f"{f}_{p}"][a:b, :2] for p in ("heel", "toe")])
            contacts.append(
                (
                    b - a,
                    float(np.median(rise[f][a:b])),
                    float(np.median(rise_s[f][a:b])),
                    xy.min(axis=0) - params.footprint_margin,
                    xy.max(axis=0) + params.footprint_margin,
                    (a, b),
                )
            )
    boxes: list[SupportBox] = []
    weights: list[int] = []
    for n, top_h, top, lo, hi, seg in sorted(contacts, key=lambda c: c[5]):
        for i, box in enumerate(boxes):
            if (
                abs(box.top_human - top_h) < params.merge_height
                and _gap(box.lo, box.hi, lo, hi) <= params.merge_gap
            ):
                w = weights[i]
                box.top = (box.top * w + top * n) / (w + n)
                box.top_human = (box.top_human * w + top_h * n) / (w + n)
                box.lo, box.hi = np.minimum(box.lo, lo), np.maximum(box.hi, hi)
                box.segments.append(seg)
                weights[i] = w + n
                break
        else:
            boxes.append(SupportBox(lo, hi, top, top_h, [seg]))
            weights.append(n)

    _trim_overlaps(boxes)
    ground = {f: np.zeros(T) for f in FEET}
    ground_h = {f: np.zeros(T) for f in FEET}
    on_support = np.zeros(T, bool)
    for f in FEET:
        for box in sorted(boxes, key=lambda b: b.top):  # the highest box that holds the foot wins
            inside = np.zeros(T, bool)
            for p in ("heel", "toe"):
                xy = scaled[f"{f}_{p}"][:, :2]
                inside |= np.all((xy >= box.lo) & (xy <= box.hi), axis=1)
            over = inside & (rise[f] >= box.top_human - params.on_box_tolerance)
            ground[f][over], ground_h[f][over] = box.top, box.top_human
            on_support |= over & (rise[f] - box.top_human < params.min_height)
    margin = int(round(params.flat_margin * fps))
    raised = (
        binary_dilation(on_support, iterations=margin)
        if margin > 0 and on_support.any()
        else on_support
    )
    near = box_near(boxes, T, params.near_time * fps)
    return Support(boxes, ground, ground_h, on_support, ~raised, near, params.footprint_margin)


def _trim_overlaps(boxes: list[SupportBox]) -> None:
    """Where a higher box's footprint overlaps a lower one's (the margins of two steps of a
    stair), cut the higher one back to the lower one's edge, along the axis of least overlap:
    the lower box's feet stood there, so the higher box's side (its riser) is further on."""
    for low in sorted(boxes, key=lambda b: b.top):
        for high in boxes:
            if high.top <= low.top:
                continue
            overlap = np.minimum(low.hi, high.hi) - np.maximum(low.lo, high.lo)
            if np.any(overlap <= 0.0):
                continue
            axis = int(np.argmin(overlap))
            if high.hi[axis] - low.hi[axis] >= low.lo[axis] - high.lo[axis]:
                high.lo[axis] = max(high.lo[axis], low.hi[axis])  # high lies on the far side
            else:
                high.hi[axis] = min(high.hi[axis], low.lo[axis])


def box_near(boxes: list[SupportBox], T: int, frames: float) -> np.ndarray:
    """(T, B) bool: frames within `frames` of one of box b's foot contacts (its segments)."""
    near = np.zeros((T, len(boxes)), bool)
    margin = int(round(frames))
    for b, box in enumerate(boxes):
        for a, z in box.segments:
            near[max(0, a - margin) : min(T, z + margin), b] = True
    return near


def human_clear(
    boxes: list[SupportBox], points: np.ndarray, margin: float, depth: float = 0.0
) -> np.ndarray:
    """(T, B) bool: no point of the scaled human skeleton points (T, S, 3) m (robot world) is
    more than `depth` m inside the solid part of box b (`SupportBox.solid(margin)`) on frame t."""
    out = np.ones((len(points), len(boxes)), bool)
    for b, box in enumerate(boxes):
        lo, hi = box.solid(margin)
        inside = np.all((points > lo + depth) & (points < hi - depth), axis=-1)
        out[:, b] = ~inside.any(axis=1)
    return out
