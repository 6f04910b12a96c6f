"""Post-IK cleanup of a clip: zero-phase low-pass, planted legs re-solved, root lowered where a
stretched leg cannot reach, joint ranges, joint speeds, floor.

Order matters: the filter first (it may overshoot a range or a speed by a little and moves planted
feet by millimetres; where it sinks two bodies into each other that the IK kept apart, the IK's
poses come back there), then the planted legs are re-solved (`replant.py`); where a planted
foot still hangs above its spot (a heel strike with the knee straight: the scaled human leg reaches
further than the G1's) by more than a tolerance, the root is lowered by the excess, less wherever
that would put a body below the floor, and the legs re-solved, in up to `reach_passes` passes (a
stretched leg that is also short horizontally gains less height than the drop, so what remains is
lowered again); where the re-solved legs now cut into another body, they keep the filtered IK
pose; then ranges and speeds are enforced, and last the whole robot is lifted wherever a body
would be below the floor. Lowering and lifting use the same smooth envelope, never below the needed height: a
running maximum over 2r+1 frames averaged over the same 2r+1 frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np
from scipy.ndimage import maximum_filter1d, uniform_filter1d
from scipy.signal import butter, filtfilt

from ...motionlib import quat as Q
from ...motionlib.robot import RobotGeometry, chain_hinges
from ..mapping import IKTargets
from .collisions import CollisionScanner
from .replant import LegReplanter, ReplantParams


@dataclass(frozen=True)
class CleanupParams:
    cutoff_hz: float = 10.0  # low-pass cutoff; the filter is skipped when at or above Nyquist
    order: int = (
        2  # Butterworth order (applied forward and backward: zero phase, order 4 magnitude)
    )
    floor_window: float = 0.1  # s, half width r of the floor-lift and root-lowering envelopes
    reach_tolerance: float = (
        0.0005  # m a planted foot may stay above its spot before the root is lowered
    )
    reach_passes: int = 3  # lower-and-re-solve passes (0: never lower the root)
    # m: where the re-solved legs overlap another body by more than this deeper than the IK's
    # pose did (the IK holds a leg off a hanging arm; the re-solve only knows the foot target),
    # the legs keep the IK's pose there, faded in and out over the floor_window envelope
    self_tolerance: float = 0.002
    # fraction of the robot's joint velocity limits the final trajectory keeps to: the filter
    # and the re-solved legs may add speed to a leg the IK held at its budget (85 %); a
    # reference asking for the motors' full speed is one a tracking policy cannot follow
    speed_fraction: float = 0.88
    # a limb whose step is too fast slows down as a whole (enforce_joint_limits); False: each
    # joint is clipped alone
    limb_speed: bool = True
    # rad: the floor lift also checks poses between two frames (linear in the joints, as the
    # library resamples), as many as keep the joints' step between checked poses below this
    # (none where a frame's step is below it): at 1.5-2x speed a foot rolling off its toe, an
    # arm swung at full speed, pass 5-15 mm below the floor between two frames above it;
    # 0: the frames only
    floor_step: float = 0.1
    replant: ReplantParams = field(default_factory=ReplantParams)  # the planted legs' re-solve


def lowpass(x: np.ndarray, fps: float, params: CleanupParams) -> np.ndarray:
    """Zero-phase Butterworth low-pass of x (T, ...) along time; unchanged if too short."""
    if params.cutoff_hz >= 0.5 * fps:
        return x
    b, a = butter(params.order, params.cutoff_hz / (0.5 * fps))
    if len(x) <= 3 * max(len(a), len(b)):
        return x
    return filtfilt(b, a, x, axis=0, padtype="odd")


def smooth_qpos(qpos: np.ndarray, fps: float, params: CleanupParams) -> np.ndarray:
    """Low-pass root position, root orientation (sign-continuous quaternions, renormalised) and joints."""
    out = qpos.copy()
    quat = qpos[:, 3:7].copy()
    flips = np.cumprod(np.where(np.sum(quat[1:] * quat[:-1], axis=1) < 0, -1.0, 1.0))
    quat[1:] *= flips[:, None]
    out[:, :3] = lowpass(qpos[:, :3], fps, params)
    out[:, 3:7] = Q.normalize(lowpass(quat, fps, params))
    out[:, 7:] = lowpass(qpos[:, 7:], fps, params)
    return out


def limb_groups(model: mujoco.MjModel, joint_names) -> list[np.ndarray]:
    """The robot's hinges (indices into `joint_names`) grouped by limb: the joints on the chain
    from the root to each leaf body (a foot, a hand) that no other leaf's chain shares, and the
    shared ones (the waist, shared by both arms) grouped by the leaves that share them."""
    names = list(joint_names)
    hinged = np.zeros(model.nbody, dtype=bool)
    hinged[model.jnt_bodyid[model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE]] = True
    below = hinged.copy()  # some hinge in the body's subtree, itself excluded after this
    for b in range(model.nbody - 1, 0, -1):
        below[model.body_parentid[b]] |= below[b]
    has_child = np.zeros(model.nbody, dtype=bool)
    for b in range(1, model.nbody):
        if below[b]:
            has_child[model.body_parentid[b]] = True
    users: dict[int, list[int]] = {}
    for leaf in np.flatnonzero(hinged & ~has_child).tolist():
        for j in chain_hinges(model, leaf):
            users.setdefault(j, []).append(leaf)
    groups: dict[tuple, list[int]] = {}
    for j, leaves in users.items():
        groups.setdefault(tuple(leaves), []).append(names.index(model.joint(j).name))
    return [np.array(sorted(g)) for g in groups.values()]


def enforce_joint_limits(
    joint_pos: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    vmax: np.ndarray,
    fps: float,
    groups: list[np.ndarray] | None = None,
) -> np.ndarray:
    """Clip joints (T, J) rad into [lo, hi] and limit every frame-to-frame step to vmax / fps.

    The step limit is a causal pass (a step toward an in-range value stays in range); it only
    acts where the filtered IK exceeded a speed limit, which the IK's own limit makes rare. With
    `groups` (index arrays, `limb_groups`) a limb whose step is too fast has the whole step
    scaled down by the fastest joint's excess, so the limb moves along its own path, slower
    (a per-joint clip would mix joints from two poses: a foot leaving its spot at a lift-off
    swings off the path the leg's own poses trace); joints in no group are clipped alone.
    """
    q = np.clip(joint_pos, lo, hi)
    step = vmax / fps
    dq = np.diff(q, axis=0)
    if np.all(np.abs(dq) <= step):
        return q
    groups = groups or []
    rest = np.setdiff1d(np.arange(q.shape[1]), np.concatenate([*groups, np.zeros(0, int)]))
    for t in range(1, len(q)):
        d = q[t] - q[t - 1]
        if np.all(np.abs(d) <= step):
            continue
        for g in groups:
            excess = np.max(np.abs(d[g]) / step[g])
            if excess > 1.0:
                d[g] /= excess
        d[rest] = np.clip(d[rest], -step[rest], step[rest])
        q[t] = q[t - 1] + d
    return q


def envelope(need: np.ndarray, fps: float, params: CleanupParams) -> np.ndarray:
    """Smooth (T,) curve >= need (T,) >= 0: running max over 2r+1 frames, then their mean."""
    r = max(1, int(round(params.floor_window * fps)))
    smooth = uniform_filter1d(
        maximum_filter1d(need, 2 * r + 1, mode="nearest"), 2 * r + 1, mode="nearest"
    )
    return np.maximum(
        smooth, need
    )  # the envelope covers the need by construction; this guards rounding


def between_frames(qpos: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, nq) between consecutive frames of qpos (T, nq) and the frame t (N,) each
    follows: n_t = ceil(s_t / step) - 1 of them at fractions k / (n_t + 1) between frames t and
    t + 1, s_t the largest joint step or root turn (rad) between them; root position and joints
    linear, root rotation slerped (as `resample`)."""
    q0, q1 = qpos[:-1], qpos[1:]
    turn = 2.0 * np.arccos(np.clip(np.abs(np.sum(q0[:, 3:7] * q1[:, 3:7], axis=1)), 0.0, 1.0))
    largest = np.maximum(np.abs(q1[:, 7:] - q0[:, 7:]).max(axis=1, initial=0.0), turn)
    n = np.ceil(largest / step - 1e-9).astype(int) - 1  # (T - 1,)
    n = np.maximum(n, 0)
    seg = np.repeat(np.arange(len(n)), n)  # (N,)
    k = np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n) + 1  # 1 .. n_t within a segment
    a = (k / (n[seg] + 1))[:, None]
    out = q0[seg] + a * (q1[seg] - q0[seg])
    out[:, 3:7] = Q.slerp(q0[seg, 3:7], q1[seg, 3:7], a[:, 0])
    return out, seg


def lift_off_floor(
    qpos: np.ndarray, scanner: CollisionScanner, fps: float, params: CleanupParams
) -> tuple[np.ndarray, np.ndarray]:
    """Raise the root wherever a body is below the floor, on the frames or between two of them
    (`floor_step`: a between pose below the floor raises both frames by its depth, which raises
    the pose by as much); returns (qpos, lift (T,) m)."""
    depth = scanner(qpos).floor_depth
    if params.floor_step > 0 and len(qpos) > 1:
        between, seg = between_frames(qpos, params.floor_step)
        gap = np.zeros(len(qpos) - 1)
        if len(seg):
            np.maximum.at(gap, seg, scanner(between).floor_depth)
        depth[:-1] = np.maximum(depth[:-1], gap)
        depth[1:] = np.maximum(depth[1:], gap)
    if not depth.any():
        return qpos, depth
    lift = envelope(depth, fps, params)
    out = qpos.copy()
    out[:, 2] += lift
    return out, lift


def lower_to_reach(
    qpos: np.ndarray,
    targets: IKTargets,
    replant: LegReplanter,
    scanner: CollisionScanner,
    fps: float,
    params: CleanupParams,
    blend_frames: int,
) -> np.ndarray:
    """Lower the root where a planted foot cannot reach its spot, then re-solve the planted legs.

    Where lowering would push a body (a swinging foot, the planted foot's other sole spheres) into
    the floor, the drop is reduced by that depth again, so the final floor lift has nothing to undo.
    """

    def lowered(drop: np.ndarray) -> np.ndarray:
        out = qpos.copy()
        out[:, 2] -= drop
        return replant(out, targets, blend_frames)

    drop = np.zeros(len(qpos))
    out = qpos
    for _ in range(params.reach_passes):
        short = np.maximum(replant.unreached_height(out, targets) - params.reach_tolerance, 0.0)
        if not short.any():
            break
        drop = drop + envelope(short, fps, params)
        out = lowered(drop)
        depth = np.zeros(len(out))
        moved = drop > 0
        depth[moved] = scanner(out[moved]).floor_depth
        if depth.any():
            drop = np.maximum(drop - envelope(depth, fps, params), 0.0)
            out = lowered(drop)
    return out


def unfilter_self_contacts(
    smoothed: np.ndarray,
    raw: np.ndarray,
    self_scanner: CollisionScanner,
    fps: float,
    params: CleanupParams,
) -> tuple[np.ndarray, np.ndarray]:
    """smoothed (T, nq) blended back to the unfiltered IK poses raw (T, nq) wherever the filter
    put two bodies deeper into each other than the IK's pose has them by more than
    `params.self_tolerance` (the IK keeps every pair apart; the filter, mixing neighbouring
    frames, can pass a swinging hand through a hip), faded in and out over the floor_window
    envelope; the root rotation is blended as a normalised quaternion sum. Returns the poses
    and their deepest body-pair overlap (T,) m, which `keep_self_clearance` reuses."""
    depth = self_scanner(smoothed).self_depth
    near = np.flatnonzero(depth > params.self_tolerance)
    if near.size == 0:
        return smoothed, depth
    deeper = depth[near] > self_scanner(raw[near]).self_depth + params.self_tolerance
    if not deeper.any():
        return smoothed, depth
    need = np.zeros(len(smoothed))
    need[near[deeper]] = 1.0
    w = np.minimum(envelope(need, fps, params), 1.0)[:, None]
    out = smoothed + w * (raw - smoothed)
    sign = np.where(np.sum(raw[:, 3:7] * smoothed[:, 3:7], axis=1, keepdims=True) < 0, -1.0, 1.0)
    out[:, 3:7] = Q.normalize(smoothed[:, 3:7] + w * (sign * raw[:, 3:7] - smoothed[:, 3:7]))
    changed = np.flatnonzero(w[:, 0] > 0)
    depth = depth.copy()
    depth[changed] = self_scanner(out[changed]).self_depth
    return out, depth


def keep_self_clearance(
    qpos: np.ndarray,
    reference: np.ndarray,
    legs: list[tuple[np.ndarray, np.ndarray]],
    self_scanner: CollisionScanner,
    fps: float,
    params: CleanupParams,
    reference_depth: np.ndarray | None = None,
) -> np.ndarray:
    """qpos (T, nq) with legs blended back to `reference` (T, nq), the pose before the re-solve,
    wherever the deepest body-pair overlap is more than `params.self_tolerance` deeper than the
    reference's (the root's height changes no self distance; `reference_depth` (T,) m: the
    reference's, if already scanned), faded in and out over the floor_window envelope. `legs`:
    per leg, its qpos entries and its bodies (nbody,) bool (`LegReplanter.leg_groups`); a leg
    comes back where one of its bodies is in an overlap deeper than the tolerance, so a planted
    foot stays on its spot while the other leg clears (both legs where neither is in one). Only
    frames whose legs moved are scanned (by more than 1e-4 rad, which moves a leg geom by less
    than 0.1 mm)."""
    every = np.concatenate([idx for idx, _ in legs])
    moved = np.flatnonzero(np.abs(qpos[:, every] - reference[:, every]).max(axis=1) > 1e-4)
    if moved.size == 0:
        return qpos
    before = (
        self_scanner(reference[moved]).self_depth
        if reference_depth is None
        else reference_depth[moved]
    )
    after = self_scanner(qpos[moved]).self_depth
    # deeper by more than the tolerance: the same overlap elsewhere (an arm in the torso, which
    # the legs do not move) reads a little differently once the root is lowered
    sunk = moved[after > before + params.self_tolerance]
    if sunk.size == 0:
        return qpos
    need = np.zeros((len(legs), len(qpos)))
    for t in sunk:
        pairs = self_scanner.contact_bodies(qpos[t], params.self_tolerance)
        mine = [bodies[pairs].any() for _, bodies in legs]
        need[:, t] = mine if any(mine) else True
    out = qpos.copy()
    for (idx, _), n in zip(legs, need):
        if n.any():
            keep = np.minimum(envelope(n, fps, params), 1.0)[:, None]
            out[:, idx] += keep * (reference[:, idx] - qpos[:, idx])
    return out


def cleanup(
    qpos: np.ndarray,
    targets: IKTargets,
    robot: RobotGeometry,
    scanner: CollisionScanner,
    replant: LegReplanter,
    fps: float,
    params: CleanupParams,
    blend_frames: int,
    self_scanner: CollisionScanner,
) -> tuple[np.ndarray, np.ndarray]:
    """Filtered, replanted, limited, floor-free qpos (T, nq) and the floor lift applied (T,) m.
    `scanner`: floor contacts; `self_scanner`: robot-robot contacts on the URDF geometry, which
    keep the re-solved legs out of the other bodies (`keep_self_clearance`)."""
    smoothed, depth = unfilter_self_contacts(
        smooth_qpos(qpos, fps, params), qpos, self_scanner, fps, params
    )
    out = replant(smoothed, targets, blend_frames)
    out = lower_to_reach(out, targets, replant, scanner, fps, params, blend_frames)
    out = keep_self_clearance(out, smoothed, replant.leg_groups, self_scanner, fps, params, depth)
    adr = robot.joint_qpos
    vmax = params.speed_fraction * robot.cfg.velocity_limit
    groups = limb_groups(robot.model, robot.cfg.joint_names) if params.limb_speed else None
    out[:, adr] = enforce_joint_limits(
        out[:, adr], robot.joint_range[:, 0], robot.joint_range[:, 1], vmax, fps, groups
    )
    return lift_off_floor(out, scanner, fps, params)
