"""Planted robot foot targets: during a contact the foot rests on the floor and does not slide.

While the toe is down (foot flat, or heel rising) the foot pivots about its front contact spheres,
which stay put on the floor; its pitch is the one that brings the ankle to the human's (scaled)
ankle height, zero within a small dead zone (a flat foot), its roll is zero, and its heading is
the one it landed with (`ContactParams.hold_heading`): a foot turning on the floor about its toes
sweeps its heel and sole centre across it, a slide of the whole foot. The G1 foot is
one rigid sole: where the human heel rises about the toe joint (the toe segment, whose
orientation the map uses for the foot, staying flat) the whole robot foot must tilt, and
computing the tilt from the ankle height makes "flat" and "heel rising" one continuous motion.
On the heel only (heel strike, toes up) the foot keeps the human orientation and pivots about its
back spheres. The change is blended out over a few frames either side of each contact so the
target stays continuous. On the toes with the ankle slow as well (crouching, kneeling) the human
foot pivots about the toe; there the whole planted pose is held (`hold_resting`, whole_pose), or
the robot foot, turning about its held point, slides on the floor.
"""

from __future__ import annotations

import numpy as np

from ...motionlib import quat as Q
from ...motionlib.robot import Sole
from .contacts import ANCHOR, FLAT, NONE, TOE, ContactParams


def blend_frames(params: ContactParams, fps: float) -> int:
    return max(1, int(round(params.blend_time * fps)))


def plant_foot(
    pos: np.ndarray,
    quat: np.ndarray,
    state: np.ndarray,
    sole: Sole,
    fps: float,
    params: ContactParams,
    ground: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Planted foot body targets: pos (T, 3) m and quat (T, 4) wxyz from the raw ones.

    state: (T,) contact_state. ground: (T,) m height of the surface under the foot (the floor,
    z = 0, if None; a box top where `support.py` found one); sole anchors are at sphere-centre
    height, so a planted anchor sits at z = ground + sole.radius.
    """
    T = len(pos)
    ground = np.zeros(T) if ground is None else ground
    out_p, out_q = pos.copy(), quat.copy()
    anchors = {st: sole.anchors[name] for st, name in ANCHOR.items()}
    toe_down = (state == FLAT) | (state == TOE)
    pivot_q = quat.copy()
    ankle_z = pos[toe_down, 2] - ground[toe_down] - params.flat_dead_zone  # above the ground
    heading = _run_start(quat, toe_down) if params.hold_heading else quat
    pivot_q[toe_down] = _toe_pivot(ankle_z, heading[toe_down], anchors[TOE], sole.radius)
    rotated = {st: Q.rotate(pivot_q, np.broadcast_to(a, (T, 3))) for st, a in anchors.items()}
    anchor_w = None
    for t in np.flatnonzero(state != NONE).tolist():
        s = int(state[t])
        if t == 0 or state[t - 1] == NONE or ANCHOR[int(state[t - 1])] != ANCHOR[s]:
            # The held point changes: start from the pose actually reached (the planted one if the
            # contact goes on), so the target does not jump.
            base_p, base_q = (
                (out_p[t - 1], out_q[t - 1])
                if t > 0 and state[t - 1] != NONE
                else (pos[t], quat[t])
            )
            anchor_w = base_p + Q.rotate(base_q, anchors[s])
            anchor_w[2] = ground[t] + sole.radius
        out_p[t], out_q[t] = anchor_w - rotated[s][t], pivot_q[t]
    return _blend(
        pos,
        quat,
        out_p,
        out_q,
        state != NONE,
        blend_frames(params, fps),
        land=params.land_over_spot,
    )


def _run_start(x: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """x (T, ...) with every frame of each run of `mask` (T,) bool replaced by the run's first."""
    idx = np.arange(len(mask))
    start = np.maximum.accumulate(np.where(mask & ~np.r_[False, mask[:-1]], idx, 0))
    return x[np.where(mask, start, idx)]


def _toe_pivot(ankle_z: np.ndarray, quat: np.ndarray, toe: np.ndarray, radius: float) -> np.ndarray:
    """(N, 4) foot orientations: the heading of `quat` (N, 4), pitched down about the toe anchor
    (3,) (in the foot frame, x forward, z up) so that the foot origin is at height ankle_z (N,) m
    while the anchor sits at z = radius: a_x sin(p) - a_z cos(p) = ankle_z - radius."""
    amp = np.hypot(toe[0], toe[2])
    phase = np.arctan2(-toe[2], toe[0])
    pitch = np.arcsin(np.clip((ankle_z - radius) / amp, -1.0, 1.0)) - phase
    pitch = np.clip(pitch, 0.0, 0.5 * np.pi - phase)
    half = 0.5 * pitch
    ry = np.stack([np.cos(half), np.zeros_like(half), np.sin(half), np.zeros_like(half)], axis=-1)
    return Q.mul(Q.from_yaw(Q.yaw(quat)), ry)


def fade_weights(contact: np.ndarray, frames: int) -> tuple[np.ndarray, np.ndarray]:
    """For every frame: the nearest contact frame (T,) int and a weight (T,) that is 1 on contact
    frames and falls linearly to 0 over `frames` frames away from them (0 everywhere if none)."""
    T = len(contact)
    idx = np.arange(T)
    last = np.maximum.accumulate(np.where(contact, idx, -1))  # nearest contact frame at or before t
    nxt = np.minimum.accumulate(np.where(contact, idx, T)[::-1])[::-1]  # ... at or after t
    d_last = np.where(last >= 0, idx - last, T)
    d_next = np.where(nxt < T, nxt - idx, T)
    src = np.clip(np.where(d_last <= d_next, last, nxt), 0, T - 1)
    w = np.clip(1.0 - np.minimum(d_last, d_next) / (frames + 1), 0.0, 1.0)
    return src, w


def _blend(
    pos, quat, new_p, new_q, contact, frames, land: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Carry the contact frames' correction (new - raw) into the `frames` frames around each
    contact, fading linearly to zero, so the target has no jump where a contact starts or ends.
    With `land`, before a contact the horizontal position fades toward the contact's first
    target itself (new[s] - raw[t] instead of new[s] - raw[s]): the approach ends over the spot."""
    src, w = fade_weights(contact, frames)
    around = (~contact) & (w > 0)
    if not around.any():
        return new_p, new_q
    s = src[around]
    dp = new_p[s] - pos[s]
    if land:
        before = s > np.flatnonzero(around)
        dp[before, :2] = new_p[s[before], :2] - pos[around][before, :2]
    dq = Q.mul(new_q[s], Q.conj(quat[s]))
    ident = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), dq.shape)
    new_p[around] = pos[around] + w[around, None] * dp
    new_q[around] = Q.mul(Q.slerp(ident, dq, w[around]), quat[around])
    return new_p, new_q


def hold_resting(
    pos: np.ndarray,
    quat: np.ndarray,
    rest: np.ndarray,
    fps: float,
    params: ContactParams,
    whole_pose: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """pos (T, 3) m and quat (T, 4) wxyz of a body target held still over each resting segment
    rest (T,) bool, at where the segment starts; blended out around it like a planted foot.
    Only the horizontal position is held, unless whole_pose: then position and orientation
    (a foot planted on its toes, which would otherwise pivot about them and slide)."""
    out_p, out_q = pos.copy(), quat.copy()
    start = None
    for t in range(len(pos)):
        if rest[t]:
            start = t if start is None else start
            if whole_pose:
                out_p[t], out_q[t] = pos[start], quat[start]
            else:
                out_p[t, :2] = pos[start, :2]
        else:
            start = None
    return _blend(pos, quat, out_p, out_q, rest, blend_frames(params, fps))


def sole_down(quat: np.ndarray, params: ContactParams) -> np.ndarray:
    """(T,) bool: the foot targets quat (T, 4) have the sole facing the floor."""
    up = Q.rotate(quat, np.broadcast_to(np.array([0.0, 0.0, 1.0]), (len(quat), 3)))
    return up[:, 2] > params.sole_down_cos


def lift_above_floor(
    pos: np.ndarray, quat: np.ndarray, sole: Sole, clearance: np.ndarray | float = 0.0
) -> np.ndarray:
    """pos (T, 3) raised where a contact sphere of the foot pose would be below z = clearance (T,) m
    (the ground under the foot, plus any swing clearance above it)."""
    T = len(pos)
    lowest = (
        np.min([Q.rotate(quat, np.broadcast_to(c, (T, 3)))[:, 2] for c in sole.centres], axis=0)
        + pos[:, 2]
        - sole.radius
    )
    out = pos.copy()
    out[:, 2] += np.maximum(0.0, clearance - lowest)
    return out
