"""Foot contacts from the human data: which of a foot's heel and toe joints rest on the floor.

A heel (ankle joint) or toe joint is in contact while it is low (height above its own planted
height, which is found per clip) and slow (horizontal speed), with hysteresis so that noise does
not chatter. Thresholds are in the human's metres, before scaling. Planting the robot foot on
those contacts is `planting.py`'s job.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NONE, FLAT, TOE, HEEL = 0, 1, 2, 3
ANCHOR = {FLAT: "toe", TOE: "toe", HEEL: "heel"}  # the sole point held still in each state


@dataclass(frozen=True)
class ContactParams:
    """Contact detection (human metres, m/s) and blending (s)."""

    height_on: float = 0.03  # enter contact below this height above the planted height ...
    speed_on: float = 0.30  # ... and below this horizontal speed
    height_off: float = 0.05  # leave contact above this height ...
    # ... or above this speed. Between on and off a foot the human shuffles low over the floor
    # (0.3-0.45 m/s, its toe 1-3 cm up) stayed held on its spot, and swing drag counts it (first
    # 60 s, drag % 0.45 -> 0.38: walk4 3.5 -> 1.6, obstacles1 4.1 -> 3.0, dance1 3.8 -> 2.7, walk4
    # as an AMASS file 10.2 -> 7.2; slide within 0.04 cm/s, dance1 at 2x 1.86 -> 1.78)
    speed_off: float = 0.38
    slow_speed: float = 0.20  # frames this slow count for the planted-height estimate ...
    planted_percentile: float = 5.0  # ... which is this percentile of their heights ...
    min_slow_frames: int = 5  # ... when at least this many frames are slow, else
    fallback_percentile: float = 2.0  # this percentile of all frames' heights
    blend_time: float = 0.15  # planting blended out over this long either side of a contact
    planted_weight_gain: float = 5.0  # foot position weight multiplier while in contact
    flat_dead_zone: float = 0.005  # m (robot), ankle rise above flat that still counts as flat
    sole_down_cos: float = 0.5  # a foot is planted on its sole only while the target sole normal
    # is within 60 deg of vertical: kneeling or lying, the human foot rests on its instep or side
    swing_clearance: float = 1.1  # out of contact the foot's lowest point clears the floor at
    # least this many times as high as the leg-scaled human ankle and toe do (the smaller rise of
    # the two): a clip's single best-fit scale of the whole body runs up to 8% above the leg's
    # (the G1 is wider at the hips and shoulders than the scaled actor); 0 turns it off
    clearance_fade: float = 0.034  # s, the clearance fades out this long before and after a contact
    # Any mapped segment (knee, hand, pelvis, a foot on its instep) rests on the floor while its
    # human joint is this low above the human floor and this slow (m, m/s; hysteresis as above);
    # its robot body is then held where it came to rest (the floor itself is an IK constraint).
    rest_height_on: float = 0.12
    rest_height_off: float = 0.16
    rest_speed_on: float = 0.15
    rest_speed_off: float = 0.30
    # a foot whose toes are down keeps the heading it landed with until it lifts off (planting.py);
    # False: it turns with the human foot, about its held toe point
    hold_heading: bool = True
    # in the blend_time before a contact the foot's horizontal target moves onto the spot it
    # will hold (faded in like the planting), instead of the human foot's path shifted by the
    # contact's correction: a foot the human lands at speed within a frame (fast steps, 1.5-2x
    # motion) is over its spot before it sets down, not swept across it; its height still
    # follows the human's. False: the shifted path
    land_over_spot: bool = True
    toe_hold_speed: float = 0.30  # m/s: a foot planted on its toes whose ankle is this slow too
    # (crouching, kneeling: not a toe-off, where the ankle swings forward) holds its whole pose,
    # position and orientation; the speed below which a foot joint enters contact; 0 turns it off


def horizontal_speed(pos: np.ndarray, fps: float) -> np.ndarray:
    """(T,) m/s horizontal speed of a point track (T, 3), central differences."""
    if len(pos) < 2:
        return np.zeros(len(pos))
    v = np.gradient(pos[:, :2], axis=0) * fps
    return np.linalg.norm(v, axis=-1)


def planted_height(tracks: list[np.ndarray], fps: float, params: ContactParams) -> float:
    """Height (m) of a joint when planted, from its tracks (T, 3) on both sides: a low
    percentile of its heights while slow (all frames if it is hardly ever slow)."""
    z = np.concatenate([t[:, 2] for t in tracks])
    slow = np.concatenate([horizontal_speed(t, fps) < params.slow_speed for t in tracks])
    if slow.sum() >= params.min_slow_frames:
        return float(np.percentile(z[slow], params.planted_percentile))
    return float(np.percentile(z, params.fallback_percentile))


def detect(
    height: np.ndarray, speed: np.ndarray, params: ContactParams, resting: bool = False
) -> np.ndarray:
    """(T,) bool contact of one joint with hysteresis; height (T,) m above planted, speed (T,) m/s.
    resting: the thresholds of any segment resting on the floor (rest_*) instead of a foot's."""
    p = params
    h_on, h_off, v_on, v_off = (
        (p.rest_height_on, p.rest_height_off, p.rest_speed_on, p.rest_speed_off)
        if resting
        else (p.height_on, p.height_off, p.speed_on, p.speed_off)
    )
    enter = (height < h_on) & (speed < v_on)
    leave = (height > h_off) | (speed > v_off)
    out = np.empty(len(height), dtype=bool)
    state = False
    for t, (e, lv) in enumerate(zip(enter.tolist(), leave.tolist())):
        state = (state and not lv) or (not state and e)
        out[t] = state
    return out


def contact_state(
    heel: np.ndarray, toe: np.ndarray, toe_below_heel: np.ndarray | None = None
) -> np.ndarray:
    """(T,) int NONE/FLAT/TOE/HEEL from the heel and toe contacts (T,) bool.

    toe_below_heel (T,) bool: the foot is pitched toes down. A heel-only contact there is a heel
    joint still held by the hysteresis at a toe-off, or a foot landing toes first (a step up)
    before its toes count as down: no contact yet (or any more). Held on its heel, the toes
    would sink into the ground and the planted foot be lifted off its spot; held on its toes
    instead, the foot would lose the human's roll and twist the leg."""
    state = np.where(heel & toe, FLAT, np.where(toe, TOE, np.where(heel, HEEL, NONE)))
    if toe_below_heel is not None:
        state[(state == HEEL) & toe_below_heel] = NONE
    return state
