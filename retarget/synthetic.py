"""A synthetic LAFAN1-style walk: the exact LAFAN1 skeleton and a procedural gait, in Y-up centimetres.

LAFAN1 files may not be committed (CC BY-NC-ND), so tests and examples use this clip instead.
Like LAFAN1 every bone lies along its joint's local +X and the all-zero pose is not a standing
pose: the rotation channels orient the bones. The walk is built as a desired upright world pose
per frame (root moving forward at about 1 m/s, two-bone leg IK onto planted feet with heel rise
and toe-off, arm swing, pelvis and spine motion), then every joint's local rotation is
parent^-1 * world, written as Zrotation Yrotation Xrotation degrees.

The pose is designed in a Z-up frame "D" (x forward, y left, z up, cm) and converted to the
file's Y-up frame at the end (p_Y = C^T p_D with C = bvh.Y_UP_TO_Z_UP): the walk goes along +X.
Joint frames: X along the bone; the lateral axis (body left) is local +Z; Y = Z x X.

    python -m stubborn.retarget.synthetic OUT.bvh [--seconds S] [--fps F] [--seed N]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from stubborn.retarget.bvh import LAFAN1_JOINT_NAMES, Y_UP_TO_Z_UP, BvhClip, write_clip

ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
JOINT_CHANNELS = ("Zrotation", "Yrotation", "Xrotation")

# (name, parent, OFFSET in the parent's frame, cm). Hips/spine frames: X up, Y forward, Z left.
# Bone lengths as in LAFAN1's files (docs/REFERENCES.md, LAFAN1); the Hips OFFSET is set per clip.
_SKELETON = (
    ("Hips", None, (0.0, 0.0, 0.0)),
    ("LeftUpLeg", "Hips", (0.10, 1.86, 10.55)),
    ("LeftLeg", "LeftUpLeg", (43.50, 0.0, 0.0)),
    ("LeftFoot", "LeftLeg", (42.37, 0.0, 0.0)),
    ("LeftToe", "LeftFoot", (17.30, 0.0, 0.0)),
    ("RightUpLeg", "Hips", (0.10, 1.86, -10.55)),
    ("RightLeg", "RightUpLeg", (43.50, 0.0, 0.0)),
    ("RightFoot", "RightLeg", (42.37, 0.0, 0.0)),
    ("RightToe", "RightFoot", (17.30, 0.0, 0.0)),
    ("Spine", "Hips", (6.90, -2.60, 0.0)),
    ("Spine1", "Spine", (12.59, 0.0, 0.0)),
    ("Spine2", "Spine1", (12.34, 0.0, 0.0)),
    ("Neck", "Spine2", (25.83, 0.0, 0.0)),
    ("Head", "Neck", (11.77, 0.0, 0.0)),
    ("LeftShoulder", "Spine2", (19.75, -1.48, 6.00)),
    ("LeftArm", "LeftShoulder", (11.28, 0.0, 0.0)),
    ("LeftForeArm", "LeftArm", (33.00, 0.0, 0.0)),
    ("LeftHand", "LeftForeArm", (25.20, 0.0, 0.0)),
    ("RightShoulder", "Spine2", (19.75, -1.48, -6.00)),
    ("RightArm", "RightShoulder", (11.28, 0.0, 0.0)),
    ("RightForeArm", "RightArm", (33.00, 0.0, 0.0)),
    ("RightHand", "RightForeArm", (25.20, 0.0, 0.0)),
)

ANKLE_HEIGHT = 8.0  # cm, ankle joint above the floor with the foot flat
TOE_HEIGHT = 3.0  # cm, toe joint above the floor (the toe End Site has zero length)
LANDING = 0.8  # fraction of the swing after which the foot only descends


class Lafan1Skeleton(NamedTuple):
    joint_names: list[str]  # (J,) = LAFAN1_JOINT_NAMES
    parents: np.ndarray  # (J,) int, -1 for Hips
    offsets: np.ndarray  # (J, 3) cm, Y-up file convention; Hips row is zero (set per clip)
    channels: list[tuple[str, ...]]


def lafan1_skeleton() -> Lafan1Skeleton:
    """The 22-joint LAFAN1 skeleton, bones along local +X, in LAFAN1's joint order."""
    names = [name for name, _, _ in _SKELETON]
    assert tuple(names) == LAFAN1_JOINT_NAMES
    parents = np.array([-1 if p is None else names.index(p) for _, p, _ in _SKELETON])
    offsets = np.array([o for _, _, o in _SKELETON], dtype=np.float64)
    channels = [ROOT_CHANNELS if p < 0 else JOINT_CHANNELS for p in parents]
    return Lafan1Skeleton(names, parents, offsets, channels)


@dataclass(frozen=True)
class Gait:
    """Walk parameters; lengths cm, angles degrees, times s."""

    stride: float = 110.0  # distance per gait cycle (two steps)
    cycle: float = 1.1  # s per gait cycle: 1 m/s
    duty: float = 0.62  # stance fraction of the cycle
    heel_rise: float = 0.28  # cycle phase at which the heel starts to lift (toe stays planted)
    toe_off_angle: float = 40.0  # extra foot pitch about the toe at toe-off
    reach: float = 0.22  # ankle ahead of the root at heel strike, fraction of the stride
    half_width: float = 9.5  # feet either side of the walking line
    toe_out: float = 5.0
    clearance: float = 5.0  # extra swing lift of the ankle
    toes_up: float = 15.0  # foot dorsiflexion late in the swing
    hips_height: float = 90.0  # mean root height
    bob: float = 1.2
    sway: float = 1.5
    pelvis_yaw: float = 5.0
    pelvis_roll: float = 3.0
    lean: float = 4.0  # trunk forward lean
    arm_swing: float = 18.0
    arm_abduction: float = 8.0
    elbow_flex: float = 20.0  # elbow flexion with the arm hanging; more when it swings forward
    phase: float = 0.3  # left-foot cycle phase at t = 0 (0 = left heel strike; 0.3 = mid-stance)

    @property
    def speed(self) -> float:
        return self.stride / self.cycle


def _jittered(gait: Gait, seed: int) -> Gait:
    """Small per-seed variations so different seeds give different walks (seed 0: ``gait`` itself).

    The stride varies least: with the LAFAN1 leg length a longer one would overstretch the knee.
    """
    if seed == 0:
        return gait
    rng = np.random.default_rng(seed)
    return replace(
        gait,
        stride=gait.stride * (1.0 + rng.uniform(-0.02, 0.02)),
        cycle=gait.cycle * (1.0 + rng.uniform(-0.05, 0.05)),
        arm_swing=gait.arm_swing * (1.0 + rng.uniform(-0.2, 0.2)),
        pelvis_yaw=gait.pelvis_yaw * (1.0 + rng.uniform(-0.2, 0.2)),
        phase=float(rng.uniform(0.0, 1.0)),
    )


# ----------------------------------------------------------------------------------------
# Geometry helpers (frame D: x forward, y left, z up)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _frame(x_dir: np.ndarray, z_hint: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations whose columns are X along x_dir, Z = z_hint made orthogonal, Y = Z x X."""
    x = _unit(x_dir)
    z = _unit(z_hint - np.sum(z_hint * x, axis=-1, keepdims=True) * x)
    return np.stack([x, np.cross(z, x), z], axis=-1)


def _rot(axis: str, degrees: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations about a D axis."""
    return Rotation.from_euler(axis, np.atleast_1d(degrees)[:, None], degrees=True).as_matrix()


def _body(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(T, 3, 3) trunk-segment orientation: X up, Y forward, Z left, turned by yaw/pitch(forward lean)/roll."""
    upright = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # columns: up, forward, left
    return _rot("z", yaw) @ _rot("y", pitch) @ _rot("x", roll) @ upright


def _apply(rotations: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(T, 3, 3) @ (3,) or (T, 3) -> (T, 3)."""
    return np.einsum("tij,tj->ti", rotations, np.broadcast_to(v, rotations.shape[:-1]))


# ----------------------------------------------------------------------------------------
# Feet


def _hermite(s: np.ndarray, p0, v0, p1, v1) -> np.ndarray:
    """Cubic Hermite at s in [0, 1]; v0, v1 are derivatives with respect to s."""
    s2, s3 = s * s, s * s * s
    return (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * v0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * v1


@dataclass
class _FootTrack:
    ankle: np.ndarray  # (T, 3) cm, D
    pitch: np.ndarray  # (T,) rad, foot bone (ankle -> toe) below the horizontal
    heading: np.ndarray  # (3,) horizontal unit direction the foot points to


def _heel_rise(g: Gait, flat: float, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Foot pitch (rad) and its rate (rad/s) during heel rise, sigma in [0, 1] from its start to toe-off."""
    lift = np.deg2rad(g.toe_off_angle)
    return flat + lift * sigma**2, 2.0 * lift * sigma / ((g.duty - g.heel_rise) * g.cycle)


def _on_toe(toe_xy: np.ndarray, heading: np.ndarray, foot: float, pitch: np.ndarray) -> np.ndarray:
    """(T, 3) ankle of a foot pitched by ``pitch`` (rad) about its toe joint planted at toe_xy (T, 2)."""
    xy = toe_xy - foot * np.cos(pitch)[:, None] * heading[:2]
    return np.concatenate([xy, (TOE_HEIGHT + foot * np.sin(pitch))[:, None]], axis=1)


def _swing(
    s: np.ndarray, toe_xy: np.ndarray, target_xy: np.ndarray, heading: np.ndarray, foot: float, flat: float, g: Gait
) -> tuple[np.ndarray, np.ndarray]:
    """Ankle (T, 3) and pitch (T,) over the swing, s in [0, 1]: from the toe-off state (position
    and velocity, so the motion stays smooth) to the next plant target_xy (T, 2), arriving at rest."""
    pitch0, rate0 = _heel_rise(g, flat, np.ones_like(s))
    rate0 = rate0 * (1.0 - g.duty) * g.cycle  # per unit s
    start = _on_toe(toe_xy, heading, foot, pitch0)
    v_xy = foot * (np.sin(pitch0) * rate0)[:, None] * heading[:2]
    v_z = foot * np.cos(pitch0) * rate0
    # Above its next plant at s = LANDING, then straight down: the foot does not skim the floor.
    s_xy = np.minimum(s / LANDING, 1.0)[:, None]
    xy = _hermite(s_xy, start[:, :2], v_xy * LANDING, target_xy, 0.0)
    z = _hermite(s, start[:, 2], v_z, ANKLE_HEIGHT, 0.0) + g.clearance * np.sin(np.pi * s) ** 2
    # Toes up late in the swing (peak at s = 0.6): the foot lands heel first, its toe does not slide.
    toes_up = np.deg2rad(g.toes_up) * s**3 * (1.0 - s) ** 2 / (0.6**3 * 0.4**2)
    pitch = _hermite(s, pitch0, rate0, flat, 0.0) - toes_up
    return np.concatenate([xy, z[:, None]], axis=1), pitch


def _foot_track(t: np.ndarray, g: Gait, side: float, foot: float) -> _FootTrack:
    """One foot (side +1 left, -1 right; foot = ankle-to-toe length, cm).

    Stance k: planted flat with the ankle at (x_k, side * half_width, ANKLE_HEIGHT); from
    ``heel_rise`` to toe-off the foot turns about its toe joint, which stays put. Then a swing.
    """
    flat = np.arcsin((ANKLE_HEIGHT - TOE_HEIGHT) / foot)  # foot pitch standing flat
    offset = g.phase if side > 0 else g.phase + 0.5
    u = t / g.cycle + offset
    k, phase = np.floor(u), u - np.floor(u)
    toe_out = np.deg2rad(g.toe_out) * side
    heading = np.array([np.cos(toe_out), np.sin(toe_out), 0.0])
    plant = np.stack([g.stride * (k - offset + g.reach), np.full_like(t, side * g.half_width)], axis=-1)
    toe_xy = plant + foot * np.cos(flat) * heading[:2]

    stance_pitch, _ = _heel_rise(g, flat, np.clip((phase - g.heel_rise) / (g.duty - g.heel_rise), 0.0, 1.0))
    stance_ankle = _on_toe(toe_xy, heading, foot, stance_pitch)
    s = np.clip((phase - g.duty) / (1.0 - g.duty), 0.0, 1.0)
    swing_ankle, swing_pitch = _swing(s, toe_xy, plant + np.array([g.stride, 0.0]), heading, foot, flat, g)
    swinging = phase >= g.duty
    return _FootTrack(
        ankle=np.where(swinging[:, None], swing_ankle, stance_ankle),
        pitch=np.where(swinging, swing_pitch, stance_pitch),
        heading=heading,
    )


def _leg(hip: np.ndarray, track: _FootTrack, thigh: float, shin: float) -> tuple[np.ndarray, ...]:
    """Two-bone IK: world rotations (T, 3, 3) of UpLeg, Leg, Foot, Toe with the knee bending forward."""
    d = track.ankle - hip
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(n > 0.995 * (thigh + shin)):
        raise ValueError("gait parameters overstretch the leg: lower hips_height or reach")
    d_hat = d / n
    forward = _unit(track.heading - np.sum(track.heading * d_hat, axis=-1, keepdims=True) * d_hat)
    cos_hip = (thigh**2 + n**2 - shin**2) / (2.0 * thigh * n)
    knee = hip + thigh * (cos_hip * d_hat + np.sqrt(1.0 - cos_hip**2) * forward)
    hinge = np.cross(forward, d_hat)  # body left: the knee's axis
    foot_left = np.broadcast_to(np.array([-track.heading[1], track.heading[0], 0.0]), hip.shape)
    down = -np.sin(track.pitch)[:, None]
    foot_dir = np.concatenate([np.cos(track.pitch)[:, None] * track.heading[:2], down], axis=1)
    return (
        _frame(knee - hip, hinge),
        _frame(track.ankle - knee, hinge),
        _frame(foot_dir, foot_left),
        _frame(np.broadcast_to(track.heading, hip.shape), foot_left),  # toes flat, pointing ahead
    )


# ----------------------------------------------------------------------------------------
# The whole pose


def _arm(torso: np.ndarray, yaw: np.ndarray, swing: np.ndarray, g: Gait, side: float) -> tuple[np.ndarray, ...]:
    """World rotations (T, 3, 3) of Shoulder, Arm, ForeArm, Hand: swing (deg, + forward) in the torso plane."""
    clavicle = _apply(torso, _unit(np.array([0.35, -0.15, 0.92 * side])))  # out, a little up and back
    forward = torso[:, :, 1]
    flex = g.elbow_flex + 12.0 * (swing / g.arm_swing + 1.0) / 2.0

    def hanging(angle):  # arm direction swung forward by angle (deg) about the torso's left axis
        down = _rot("x", np.full_like(angle, g.arm_abduction * side)) @ np.array([0.0, 0.0, -1.0])
        return _apply(_rot("z", yaw) @ _rot("y", -angle), down)

    left = _apply(_rot("z", yaw), np.array([0.0, 1.0, 0.0]))
    return (
        _frame(clavicle, forward),
        _frame(hanging(swing), left),
        _frame(hanging(swing + flex), left),
        _frame(hanging(swing + flex + 5.0), left),
    )


def _trunk(t: np.ndarray, theta: np.ndarray, g: Gait) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    """Root position (T, 3) cm, world rotations (T, 3, 3) of Hips .. Head (frame D), Spine2's yaw (T,) deg.

    t: (T,) s; theta: (T,) left-foot gait angle, rad, 0 at left heel strike.
    """
    double_support = 2.0 * np.pi * (g.duty - 0.5) / 2.0  # middle of the double-support phase
    mid_stance = 2.0 * np.pi * (g.duty / 2.0)
    root = np.stack(
        [
            g.speed * t,
            g.sway * np.cos(theta - mid_stance),  # over the stance foot
            g.hips_height - g.bob * np.cos(2.0 * (theta - double_support)),  # lowest in double support
        ],
        axis=-1,
    )
    yaw = -g.pelvis_yaw * np.cos(theta)  # the hip of the leg swinging forward leads
    roll = g.pelvis_roll * np.cos(theta - mid_stance)  # the swing side drops
    zero = np.zeros_like(theta)
    torso_yaw = -0.5 * yaw
    return root, {
        "Hips": _body(yaw, zero, roll),
        "Spine": _body(0.5 * yaw, zero + g.lean / 3.0, 0.5 * roll),
        "Spine1": _body(zero, zero + 2.0 * g.lean / 3.0, 0.2 * roll),
        "Spine2": _body(torso_yaw, zero + g.lean, -0.2 * roll),  # the thorax counter-rotates
        "Neck": _body(-0.2 * yaw, zero + 0.5 * g.lean, zero),
        "Head": _body(zero, zero, zero),  # the head stays level, facing ahead
    }, torso_yaw


def _world_pose(t: np.ndarray, g: Gait, skeleton: Lafan1Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Root position (T, 3) cm and world rotations (T, J, 3, 3) of every joint, frame D."""
    theta = 2.0 * np.pi * (t / g.cycle + g.phase)
    root, R, torso_yaw = _trunk(t, theta, g)
    names = skeleton.joint_names
    for side, sign in (("Left", 1.0), ("Right", -1.0)):
        # OFFSETs are in the parent's local frame, which is the same physical frame in D and Y-up.
        hip = root + _apply(R["Hips"], skeleton.offsets[names.index(f"{side}UpLeg")])
        thigh, shin, foot = (skeleton.offsets[names.index(side + part)][0] for part in ("Leg", "Foot", "Toe"))
        legs = _leg(hip, _foot_track(t, g, sign, foot), thigh, shin)
        arms = _arm(R["Spine2"], torso_yaw, -sign * g.arm_swing * np.cos(theta), g, sign)
        for part, rotation in zip(("UpLeg", "Leg", "Foot", "Toe"), legs):
            R[side + part] = rotation
        for part, rotation in zip(("Shoulder", "Arm", "ForeArm", "Hand"), arms):
            R[side + part] = rotation
    return root, np.stack([R[name] for name in names], axis=1)


def _channels(root: np.ndarray, world: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """(T, 69) raw channel values: root position (cm, Y-up) then ZYX Euler degrees per joint."""
    C = Y_UP_TO_Z_UP
    columns = [root @ C]  # p_Y = C^T p_D, row-vector form
    for j, p in enumerate(parents):
        # Root: the file's world is Y-up, so R_Y = C^T R_D; others: local = parent^T world.
        local = C.T @ world[:, j] if p < 0 else np.swapaxes(world[:, p], 1, 2) @ world[:, j]
        euler = Rotation.from_matrix(local).as_euler("ZYX", degrees=True)  # R = Rz(a) Ry(b) Rx(c)
        columns.append(np.unwrap(euler, period=360.0, axis=0))  # continuous channels, same rotations
    return np.concatenate(columns, axis=1)


def _leaves(parents: np.ndarray) -> list[int]:
    return sorted(set(range(len(parents))) - set(parents.tolist()))


def make_lafan1_walk(seconds: float = 4.0, fps: float = 30.0, seed: int = 0, gait: Gait = Gait()) -> BvhClip:
    """A walk along +X on the LAFAN1 skeleton, Y-up cm, as read from a LAFAN1 BVH file.

    Returns a BvhClip with motion (T, 69), T = round(seconds * fps), frame_time 1 / fps;
    the Hips OFFSET equals the frame-0 root position, as in LAFAN1.
    """
    skeleton = lafan1_skeleton()
    t = np.arange(int(round(seconds * fps))) / fps
    if t.size == 0:
        raise ValueError(f"{seconds} s at {fps} fps is no frame")
    root, world = _world_pose(t, _jittered(gait, seed), skeleton)
    motion = _channels(root, world, skeleton.parents)
    offsets = skeleton.offsets.copy()
    offsets[0] = motion[0, :3]
    return BvhClip(
        joint_names=list(skeleton.joint_names),
        parents=skeleton.parents,
        offsets=offsets,
        channels=list(skeleton.channels),
        frame_time=1.0 / fps,
        motion=motion,
        path=f"<synthetic lafan1 walk seed={seed}>",
        end_sites={j: np.zeros(3) for j in _leaves(skeleton.parents)},  # zero End Sites, as in LAFAN1
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="Write a synthetic LAFAN1-style walk (Y-up cm BVH).")
    parser.add_argument("out", help="output .bvh path")
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    clip = make_lafan1_walk(args.seconds, args.fps, args.seed)
    write_clip(args.out, clip)
    print(f"wrote {args.out}: {clip.num_frames} frames at {args.fps:g} fps, {clip.num_joints} joints")


if __name__ == "__main__":
    main()
