"""Synthetic AMASS npz files in the real SMPL+H and SMPL-X stage-II layouts, and a procedural walk.

For tests and benchmarks: no AMASS data ships with the project. The writers store exactly the keys,
shapes and dtypes of the real files (docs/REFERENCES.md, AMASS) and do not validate their input, so that
tests can also write broken files. Hands, jaw, eyes and DMPLs are zero.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from stubborn.retarget.amass import R_C, SMPL_JOINT_NAMES, ZERO_SHAPE_SKELETON, smpl_forward_kinematics

NUM_BETAS = 16
NUM_DMPLS = 8
# Height of SMPL's foot joint (ball of the foot) above the sole, approximate: the walk puts its lower
# foot joint this high above z = 0.
FOOT_JOINT_HEIGHT = 0.02
_KNEE_FLEXION = 1.0  # rad, peak knee flexion in swing (human walking: about 60 deg)
_TOE_LIFT = 1.5  # rad of late-swing ankle dorsiflexion per rad of knee flexion (peak about 33 deg)


class AmassPoses(NamedTuple):
    """One clip's SMPL body parameters as AMASS stores them.

    trans: (T, 3) metres; root_orient: (T, 3) and pose_body: (T, 63) axis-angle rad.
    """

    trans: np.ndarray
    root_orient: np.ndarray
    pose_body: np.ndarray


def write_smplh_npz(
    path: str | Path,
    trans: np.ndarray,
    root_orient: np.ndarray,
    pose_body: np.ndarray,
    fps: float,
    betas: np.ndarray | None = None,
    gender: str = "neutral",
) -> Path:
    """Write an SMPL+H AMASS file: poses (T,156) = root (3) | body (63) | hands (90), trans (T,3),
    mocap_framerate, betas (16), gender, dmpls (T,8); float64 as in AMASS. Returns the path."""
    num_frames = len(trans)
    poses = np.concatenate([root_orient, pose_body, np.zeros((num_frames, 90))], axis=1)
    return _save(
        path,
        poses=poses,
        trans=trans,
        mocap_framerate=fps,
        betas=_betas(betas),
        gender=np.array(gender),
        dmpls=np.zeros((num_frames, NUM_DMPLS)),
    )


def write_smplx_npz(
    path: str | Path,
    trans: np.ndarray,
    root_orient: np.ndarray,
    pose_body: np.ndarray,
    fps: float,
    betas: np.ndarray | None = None,
    gender: str = "neutral",
) -> Path:
    """Write an SMPL-X stage-II AMASS file: root_orient (T,3), pose_body (T,63), pose_hand (T,90),
    pose_jaw (T,3), pose_eye (T,6), poses (T,165) = root | body | jaw | eyes | hands, trans (T,3),
    mocap_frame_rate, betas (16), gender, surface_model_type; float64. Returns the path."""
    num_frames = len(trans)
    pose_hand, pose_jaw, pose_eye = (np.zeros((num_frames, width)) for width in (90, 3, 6))
    return _save(
        path,
        trans=trans,
        gender=np.array(gender),
        mocap_frame_rate=fps,
        betas=_betas(betas),
        root_orient=root_orient,
        pose_body=pose_body,
        pose_hand=pose_hand,
        pose_jaw=pose_jaw,
        pose_eye=pose_eye,
        poses=np.concatenate([root_orient, pose_body, pose_jaw, pose_eye, pose_hand], axis=1),
        surface_model_type=np.array("smplx"),
    )


def write_shape_npz(path: str | Path, betas: np.ndarray | None = None, gender: str = "neutral") -> Path:
    """Write an AMASS subject's ``shape.npz`` (betas (16), gender): a file that is not a motion."""
    return _save(path, betas=_betas(betas), gender=np.array(gender))


def make_amass_walk(
    seconds: float = 4.0,
    fps: float = 30.0,
    *,
    cadence_hz: float = 0.9,
    hip_amplitude: float = 0.35,
    heading: float = 0.0,
) -> AmassPoses:
    """A procedural straight walk, upright (Z-up), facing and moving along ``heading``.

    Args:
        seconds: clip length (s); frames = round(seconds * fps).
        fps: frame rate (Hz).
        cadence_hz: gait cycles (one left and one right step) per second.
        hip_amplitude: hip flexion amplitude (rad).
        heading: walking direction, rad about world z from +x.

    The stance leg (the one whose thigh sweeps backwards) carries the pelvis forwards: its foot joint
    does not slide (the root moves by minus the foot's motion relative to the root). ``trans`` z holds
    the lower foot joint, which is the stance foot's to about 1 mm, FOOT_JOINT_HEIGHT above z = 0. The
    speed follows from the gait (about 1 m/s by default).
    """
    t = np.arange(int(round(seconds * fps))) / fps
    phase = 2.0 * np.pi * cadence_hz * t
    pose_body = _walk_pose_body(phase, hip_amplitude)
    yaw = Rotation.from_rotvec([0.0, 0.0, heading])
    root_orient = np.tile((yaw * Rotation.from_matrix(R_C.T)).as_rotvec(), (len(t), 1))

    pos, _ = smpl_forward_kinematics(np.zeros((len(t), 3)), root_orient, pose_body)
    feet = pos[:, [SMPL_JOINT_NAMES.index("L_Foot"), SMPL_JOINT_NAMES.index("R_Foot")]]  # (T, 2, 3)
    # Left stance while the left thigh sweeps backwards (cos(phase) < 0), right stance otherwise.
    stance = np.where(np.cos(phase) < 0.0, 0, 1)
    frames = np.arange(len(t))
    # Root step = -(stance foot's step relative to the root), with the stance foot chosen at frame t.
    step = feet[frames[1:], stance[:-1], :2] - feet[frames[:-1], stance[:-1], :2]
    trans = np.zeros((len(t), 3))
    trans[1:, :2] = -np.cumsum(step, axis=0)
    trans[:, 2] = FOOT_JOINT_HEIGHT - feet[:, :, 2].min(axis=1)
    return AmassPoses(trans=trans, root_orient=root_orient, pose_body=pose_body)


def _walk_pose_body(phase: np.ndarray, hip_amplitude: float) -> np.ndarray:
    """(T, 63) body pose of a walk at gait phase (T,) rad. Rotations in SMPL's canonical axes
    (x left, y up, z forward): a rotation about -x swings a limb forwards."""
    sin, cos = np.sin(phase), np.cos(phase)
    # A knee flexes only while its thigh swings forward (left: cos > 0) and is straight, with zero
    # velocity, at full hip flexion, so each foot lands and takes over the stance without sliding.
    swing_l, swing_r = np.maximum(cos, 0.0) ** 2, np.maximum(-cos, 0.0) ** 2
    # Flexion (forward) angles about the zero-shape legs' own backward lean, so both legs reach equally.
    hip_l, hip_r = _leg_lean("L") + hip_amplitude * sin, _leg_lean("R") - hip_amplitude * sin
    knee_l, knee_r = _KNEE_FLEXION * swing_l, _KNEE_FLEXION * swing_r
    arm_down = 1.2  # rad, from SMPL's T-pose to arms hanging at the sides
    rotvecs = {
        "L_Hip": _about_x(-hip_l),
        "R_Hip": _about_x(-hip_r),
        "L_Knee": _about_x(knee_l),
        "R_Knee": _about_x(knee_r),
        # Ankles undo the shank's pitch (flat feet) and lift the toes late in swing: symmetric legs
        # reach equally only when both are straight, so without it the landing foot would be the
        # lower one, and slide, before it takes over.
        "L_Ankle": _about_x(hip_l - knee_l - _TOE_LIFT * knee_l * np.maximum(sin, 0.0)),
        "R_Ankle": _about_x(hip_r - knee_r - _TOE_LIFT * knee_r * np.maximum(-sin, 0.0)),
        # Arms swing against the legs of their side.
        "L_Shoulder": _compose_x_after_z(0.4 * hip_amplitude * sin, -arm_down),
        "R_Shoulder": _compose_x_after_z(-0.4 * hip_amplitude * sin, arm_down),
        "L_Elbow": np.tile([0.0, -0.3, 0.0], (len(phase), 1)),
        "R_Elbow": np.tile([0.0, 0.3, 0.0], (len(phase), 1)),
    }
    pose_body = np.zeros((len(phase), 21, 3))
    for name, rotvec in rotvecs.items():
        pose_body[:, SMPL_JOINT_NAMES.index(name) - 1] = rotvec
    return pose_body.reshape(len(phase), 63)


def _leg_lean(side: str) -> float:
    """Angle (rad) by which the zero-shape hip -> ankle line leans back from vertical in the rest pose."""
    offsets = ZERO_SHAPE_SKELETON.offsets_c
    leg = offsets[SMPL_JOINT_NAMES.index(f"{side}_Knee")] + offsets[SMPL_JOINT_NAMES.index(f"{side}_Ankle")]
    return float(np.arctan2(-leg[2], -leg[1]))  # canonical z forward, y up


def _about_x(angle: np.ndarray) -> np.ndarray:
    """(T, 3) rotvecs of rotations by angle (T,) rad about canonical x (the body's left)."""
    return np.stack([angle, np.zeros_like(angle), np.zeros_like(angle)], axis=-1)


def _compose_x_after_z(angle_x: np.ndarray, angle_z: float) -> np.ndarray:
    """(T, 3) rotvecs of Rx(angle_x) Rz(angle_z): lower the arm about z, then swing it about x."""
    rx = Rotation.from_rotvec(_about_x(angle_x))
    return (rx * Rotation.from_rotvec([0.0, 0.0, angle_z])).as_rotvec()


def _betas(betas: np.ndarray | None) -> np.ndarray:
    return np.zeros(NUM_BETAS) if betas is None else np.asarray(betas, dtype=np.float64)


def _save(path: str | Path, **arrays) -> Path:
    """np.savez to exactly ``path`` (np.savez given a name would append ``.npz``)."""
    path = Path(path)
    with open(path, "wb") as f:
        np.savez(f, **{k: np.asarray(v, dtype=np.float64) if _is_number(v) else v for k, v in arrays.items()})
    return path


def _is_number(value) -> bool:
    return np.asarray(value).dtype.kind in "biuf"
