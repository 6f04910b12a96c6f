"""AMASS motions (npz, SMPL+H and SMPL-X stage II) -> HumanMotion, by SMPL forward kinematics.

No licensed body model is needed: a built-in zero-shape SMPL skeleton (the first 22 joints, shared by
SMPL, SMPL+H and SMPL-X) gives the joint offsets. A user who has a body model may pass its path to use
the subject's own shape (needs the optional ``smplx`` package).

Frames (all right-handed, metres):

* SMPL canonical body frame ("c"): x left, y up, z forward. The body model, its rest joints and the
  axis-angle rotations stored in AMASS (``poses`` / ``root_orient`` / ``pose_body``) live in it.
* AMASS world ("w"): Z-up. AMASS folds the canonical-to-world rotation into the root rotation, so the
  world is the body model's own coordinate frame: joint positions come out directly in it.
  ``root_orient = (pi/2, 0, 0)`` (+90 deg about x) stands the body upright (canonical y -> world z),
  facing world -y with its left towards +x. ``ROOT_ORIENT_FACING_X`` (= R_C^T, 120 deg about
  (1, 1, 1)) stands it upright facing +x with its left towards +y.
* Robot-like body frame ("b"): x forward, y left, z up. ``R_C`` maps b axes into c axes:
  v_c = R_C v_b, i.e. (x, y, z)_b -> (y, z, x)_c. ``_OFFSETS_B`` below is given in b.

FK (standard SMPL, as smplx's ``batch_rigid_transform``: the root transform is [R_root | J_pelvis],
so the body rotates about its pelvis joint and ``trans`` is added afterwards):

    R_0 = exp(root_orient),              p_0 = trans + J_pelvis_c
    R_j = R_parent(j) exp(pose_j),       p_j = p_parent(j) + R_parent(j) offset_c[j]

Output orientations: ``joint_quat_w[t, j] = quat(R_j R_C)``, the world orientation of joint j's frame
with robot-like axes (x forward, y left, z up of the body part in the rest pose). In the zero pose with
``root_orient = ROOT_ORIENT_FACING_X`` every joint quaternion is the identity. With these,
``joint_pos_w[:, j] = joint_pos_w[:, parent] + rotate(joint_quat_w[:, parent], rest_offsets[j])``
where ``rest_offsets`` are the offsets in b (``_OFFSETS_B`` for the built-in skeleton).
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ...motionlib import quat
from .human import HumanMotion, MotionFileError, clip_name

SMPL_JOINT_NAMES = [
    "Pelvis", "L_Hip", "R_Hip", "Spine1", "L_Knee", "R_Knee", "Spine2", "L_Ankle", "R_Ankle", "Spine3",
    "L_Foot", "R_Foot", "Neck", "L_Collar", "R_Collar", "Head", "L_Shoulder", "R_Shoulder", "L_Elbow",
    "R_Elbow", "L_Wrist", "R_Wrist",
]  # fmt: skip
SMPL_PARENTS = np.array([-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19])
NUM_JOINTS = 22

# Maps robot-like body axes (x forward, y left, z up) into SMPL canonical axes (x left, y up, z forward).
R_C = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
ROOT_ORIENT_Z_UP = np.array([np.pi / 2, 0.0, 0.0])
ROOT_ORIENT_FACING_X = Rotation.from_matrix(R_C.T).as_rotvec()

# Zero-shape offsets from the parent joint (metres) in the robot-like frame b: SMPL's mean-shape
# skeleton, approximately (docs/REFERENCES.md, AMASS).
_OFFSETS_B = np.array([
    [0.0, 0.0, 0.0],            # Pelvis (root: no parent)
    [-0.0068, 0.0695, -0.0914],  # L_Hip
    [-0.0043, -0.0677, -0.0905],  # R_Hip
    [-0.0267, -0.0025, 0.1090],  # Spine1
    [-0.0045, 0.0343, -0.3752],  # L_Knee
    [-0.0089, -0.0383, -0.3826],  # R_Knee
    [0.0011, 0.0055, 0.1352],  # Spine2
    [-0.0437, -0.0136, -0.3980],  # L_Ankle
    [-0.0423, 0.0158, -0.3984],  # R_Ankle
    [0.0254, 0.0015, 0.0529],  # Spine3
    [0.1193, 0.0264, -0.0558],  # L_Foot (the table's L_Toe)
    [0.1233, -0.0254, -0.0481],  # R_Foot (the table's R_Toe)
    [-0.0429, -0.0028, 0.2139],  # Neck
    [-0.0341, 0.0788, 0.1217],  # L_Collar (the table's L_Thorax)
    [-0.0386, -0.0818, 0.1188],  # R_Collar
    [0.0513, 0.0052, 0.0650],  # Head
    [-0.0089, 0.0910, 0.0305],  # L_Shoulder
    [-0.0091, -0.0960, 0.0326],  # R_Shoulder
    [-0.0275, 0.2596, -0.0128],  # L_Elbow
    [-0.0214, -0.2537, -0.0133],  # R_Elbow
    [-0.0012, 0.2492, 0.0090],  # L_Wrist
    [-0.0056, -0.2553, 0.0078],  # R_Wrist
])  # fmt: skip

# Zero-shape SMPL pelvis rest joint J_pelvis_c in the canonical frame (metres): about 0.22 m below the
# model origin and 0.03 m in front of it (SMPL's regressed template pelvis, approximate). It is NOT
# rotated by root_orient: SMPL rotates the body about this joint and then adds `trans` (smplx's
# batch_rigid_transform; the same rule is used in pixelite1201/BEDLAM issue #50 to re-orient AMASS-style
# clips), so the world pelvis is trans + J_pelvis_c, a sum taken in world axes whatever the root (AMASS's
# world is the model's own frame): the -0.22 is a fixed horizontal shift along world y, +0.03 is height.
# So pelvis height = trans_z + 0.03, and with 0.92 m from pelvis to foot joints (the table) the feet
# touch z = 0 at trans_z ~ 0.9 m, the pelvis height of a standing adult: "trans is near the pelvis"
# holds for height. Rotating J_pelvis_c with the root (a common mistake, eth-ait/aitviewer issue #5)
# would instead put the pelvis at trans_z - 0.22 and sink the feet ~0.22 m into the floor. Other body
# models' templates differ mostly in the (horizontal) y component; the retargeter re-finds the ground
# per clip anyway.
PELVIS_REST_C = np.array([0.0, -0.22, 0.03])

_MOTION_KEYS = {"trans", "poses", "root_orient", "pose_body"}
_FPS_KEYS = {"amass-smplh": "mocap_framerate", "amass-smplx": "mocap_frame_rate"}
_POSES_WIDTH = {156: "amass-smplh", 165: "amass-smplx"}


class NotAMotionError(MotionFileError):
    """A readable npz that holds no motion (e.g. an AMASS subject's ``shape.npz``): skip it."""


@dataclass(frozen=True)
class SmplSkeleton:
    """The 22-joint SMPL body skeleton in its rest pose, SMPL canonical frame.

    Attributes:
        offsets_c: (22, 3) metres, each joint's offset from its parent (row 0 unused, zeros).
        pelvis_rest_c: (3,) metres, the pelvis rest joint relative to the model origin.
        source: where the shape came from (for HumanMotion.meta).
    """

    offsets_c: np.ndarray
    pelvis_rest_c: np.ndarray
    source: str


ZERO_SHAPE_SKELETON = SmplSkeleton(
    offsets_c=_OFFSETS_B @ R_C.T, pelvis_rest_c=PELVIS_REST_C, source="built-in zero-shape SMPL"
)


def smpl_forward_kinematics(
    trans: np.ndarray,
    root_orient: np.ndarray,
    pose_body: np.ndarray,
    skeleton: SmplSkeleton = ZERO_SHAPE_SKELETON,
) -> tuple[np.ndarray, np.ndarray]:
    """SMPL FK of the 22 body joints (see the module docstring for the frames).

    Args:
        trans: (T, 3) metres, AMASS ``trans``.
        root_orient: (T, 3) axis-angle rad, canonical-to-world root rotation.
        pose_body: (T, 63) axis-angle rad, joints 1..21 relative to their parents.
        skeleton: rest skeleton to pose.

    Returns:
        joint_pos_w: (T, 22, 3) metres, AMASS world (Z-up).
        joint_quat_w: (T, 22, 4) wxyz, world orientation of each joint with robot-like axes (R_j R_C).
    """
    num_frames = trans.shape[0]
    rotvecs = np.concatenate(
        [root_orient[:, None, :], pose_body.reshape(num_frames, 21, 3)], axis=1
    )
    local = (
        Rotation.from_rotvec(rotvecs.reshape(-1, 3))
        .as_matrix()
        .reshape(num_frames, NUM_JOINTS, 3, 3)
    )
    rot = np.empty_like(local)
    pos = np.empty((num_frames, NUM_JOINTS, 3))
    rot[:, 0] = local[:, 0]
    # Not rotated by the root: SMPL rotates the body about the pelvis joint itself.
    pos[:, 0] = trans + skeleton.pelvis_rest_c
    for j in range(1, NUM_JOINTS):
        p = SMPL_PARENTS[j]
        rot[:, j] = rot[:, p] @ local[:, j]
        pos[:, j] = pos[:, p] + rot[:, p] @ skeleton.offsets_c[j]
    return pos, quat.from_matrix(rot @ R_C)


def is_amass_motion(path: str | Path) -> bool:
    """True for a readable npz archive holding an AMASS motion (``trans`` plus ``poses`` or
    ``root_orient`` and ``pose_body``); False for anything else, ``shape.npz`` included."""
    try:
        keys = _archive_keys(path)
    except MotionFileError:
        return False
    return "trans" in keys and ("poses" in keys or {"root_orient", "pose_body"} <= keys)


def read_amass(
    path: str | Path, root_dir: str | Path | None = None, body_model_path: str | Path | None = None
) -> HumanMotion:
    """Read an AMASS npz (SMPL+H or SMPL-X stage II) into a HumanMotion of the 22 SMPL body joints.

    Args:
        path: the ``*.npz`` file.
        root_dir: AMASS root folder the clip is named below (``human.clip_name``).
        body_model_path: optional SMPL+H / SMPL-X model (file or folder, as ``smplx.create`` takes);
            when given, the subject's betas shape the skeleton instead of the zero-shape one.

    Raises:
        NotAMotionError: a readable npz without motion keys (e.g. ``shape.npz``).
        MotionFileError: anything else wrong with the file; the message names it.
        ImportError: body_model_path given but ``smplx`` is not installed.
    """
    with _open(path) as npz:
        keys = set(npz.files)
        if not keys & _MOTION_KEYS:
            listed = ", ".join(sorted(keys)) or "none"
            raise NotAMotionError(
                path, f"not a motion (keys: {listed}), e.g. a subject's shape.npz: skip it"
            )
        fmt, root_orient, pose_body, trans = _read_poses(path, npz, keys)
        fps = _read_fps(path, npz, keys, fmt)
        betas = (
            _load(path, npz, "betas").astype(np.float64).ravel()
            if "betas" in keys
            else np.zeros(16)
        )
        gender = _read_gender(path, npz) if "gender" in keys else "neutral"
    skeleton = ZERO_SHAPE_SKELETON
    if body_model_path is not None:
        model_gender = gender if gender in ("male", "female") else "neutral"
        skeleton = skeleton_from_body_model(
            body_model_path, fmt.removeprefix("amass-"), model_gender, betas
        )
    joint_pos_w, joint_quat_w = smpl_forward_kinematics(trans, root_orient, pose_body, skeleton)
    return HumanMotion(
        name=clip_name(path, root_dir),
        source_file=str(path),
        source_format=fmt,
        fps=fps,
        joint_names=list(SMPL_JOINT_NAMES),
        parents=SMPL_PARENTS.copy(),
        joint_pos_w=joint_pos_w,
        joint_quat_w=joint_quat_w,
        # In the robot-like frame b, so that they compose with joint_quat_w (module docstring).
        rest_offsets=skeleton.offsets_c @ R_C,
        meta={"gender": gender, "betas": betas, "skeleton": skeleton.source},
    )


def skeleton_from_body_model(
    body_model_path: str | Path, model_type: str, gender: str, betas: np.ndarray
) -> SmplSkeleton:
    """Rest skeleton of a subject from a user-supplied body model (optional ``smplx`` package).

    Args:
        body_model_path: model file or folder, as ``smplx.create`` takes it.
        model_type: "smplh" or "smplx".
        gender: "male", "female" or "neutral".
        betas: (B,) shape coefficients of the subject.
    """
    try:
        import smplx
        import torch
    except ImportError as err:
        message = "body_model_path needs the optional 'smplx' package: pip install 'stubborn[smpl]'"
        raise ImportError(message) from err
    model = smplx.create(
        str(body_model_path),
        model_type=model_type,
        gender=gender,
        num_betas=len(betas),
        use_pca=False,
    )
    with torch.no_grad():
        # Zero pose and translation: the posed joints are the rest joints.
        joints = model(betas=torch.as_tensor(betas[None], dtype=torch.float32)).joints
    rest = joints[0, :NUM_JOINTS].double().numpy()
    offsets = np.zeros_like(rest)
    offsets[1:] = rest[1:] - rest[SMPL_PARENTS[1:]]
    source = f"{model_type} model {body_model_path}"
    return SmplSkeleton(offsets_c=offsets, pelvis_rest_c=rest[0], source=source)


def _open(path: str | Path) -> np.lib.npyio.NpzFile:
    """Open an npz archive (no pickles) or raise MotionFileError."""
    try:
        with open(path, "rb") as f:
            magic = f.read(6)
    except OSError as err:
        raise MotionFileError(path, f"cannot open it ({err.strerror})") from err
    if magic == b"\x93NUMPY":
        raise MotionFileError(path, "a single .npy array, not an npz archive of AMASS keys")
    if not magic.startswith(b"PK"):  # a zip's local-file (or, when empty, end-of-directory) record
        raise MotionFileError(path, "not an npz (zip) archive")
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise MotionFileError(path, f"not a readable npz archive ({err})") from err


def _load(path, npz, key: str) -> np.ndarray:
    """npz[key], with a failure to decompress or decode it (corrupt member, pickled object) named."""
    try:
        return np.asarray(npz[key])
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise MotionFileError(path, f"cannot read {key} ({err})") from err


def _archive_keys(path: str | Path) -> set[str]:
    with _open(path) as npz:
        return set(npz.files)


def _require(path: str | Path, keys: set[str], needed: list[str]) -> None:
    missing = [k for k in needed if k not in keys]
    if missing:
        has = ", ".join(sorted(keys))
        raise MotionFileError(path, f"missing key(s) {', '.join(missing)}; the file has {has}")


def _read_poses(path, npz, keys) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
    """Returns (source_format, root_orient (T,3), pose_body (T,63), trans (T,3)), checked and finite."""
    # SMPL-X stage II splits the body pose out; its `poses` (if any) repeats it.
    stage2 = "root_orient" in keys or "pose_body" in keys
    _require(path, keys, ["root_orient", "pose_body", "trans"] if stage2 else ["poses", "trans"])
    trans = _array(path, npz, "trans", 3)
    if stage2:
        fmt = "amass-smplx"
        root_orient = _array(path, npz, "root_orient", 3)
        pose_body = _array(path, npz, "pose_body", 63)
        used = {"root_orient": root_orient, "pose_body": pose_body, "trans": trans}
    else:
        poses = _array(path, npz, "poses", None)
        fmt = _POSES_WIDTH.get(poses.shape[1])
        if fmt is None:
            width = poses.shape[1]
            raise MotionFileError(
                path, f"poses has width {width}; expected 156 (SMPL+H) or 165 (SMPL-X)"
            )
        root_orient, pose_body = poses[:, :3], poses[:, 3:66]
        # Hands, jaw and eyes are not used: bad values there do not reject the file.
        used = {"poses": poses[:, :66], "trans": trans}
    lengths = {name: a.shape[0] for name, a in used.items()}
    if len(set(lengths.values())) != 1:
        raise MotionFileError(path, f"frame counts differ: {lengths}")
    if trans.shape[0] == 0:
        raise MotionFileError(path, "no frames")
    _check_finite(path, used)
    return fmt, root_orient, pose_body, trans


def _array(path, npz, key: str, width: int | None) -> np.ndarray:
    """npz[key] as float64 (T, width); width None accepts any."""
    a = _load(path, npz, key)
    if (
        a.ndim != 2
        or (width is not None and a.shape[1] != width)
        or not np.issubdtype(a.dtype, np.number)
    ):
        want = f"(frames, {width})" if width else "(frames, width)"
        raise MotionFileError(
            path, f"{key} has shape {a.shape} dtype {a.dtype}; expected numbers {want}"
        )
    return a.astype(np.float64)


def _check_finite(path, arrays: dict[str, np.ndarray]) -> None:
    bad = {name: np.flatnonzero(~np.isfinite(a).all(axis=1)) for name, a in arrays.items()}
    bad = {name: idx[0] for name, idx in bad.items() if idx.size}
    if bad:
        frame = min(bad.values())
        names = ", ".join(name for name, i in bad.items() if i == frame)
        raise MotionFileError(path, f"NaN or Inf in {names}", frame=frame)


def _read_fps(path, npz, keys: set[str], fmt: str) -> float:
    """The frame rate (Hz), either spelling (SMPL+H writes mocap_framerate, SMPL-X mocap_frame_rate)."""
    names = [_FPS_KEYS[fmt]] + [k for k in _FPS_KEYS.values() if k != _FPS_KEYS[fmt]]
    present = [k for k in names if k in keys]
    if not present:
        raise MotionFileError(path, f"missing key {names[0]} (or {names[1]}): no frame rate")
    value = _load(path, npz, present[0])
    numeric = value.size == 1 and np.issubdtype(value.dtype, np.number)
    if not numeric or not np.isfinite(value).all() or value.item() <= 0:
        raise MotionFileError(
            path, f"{present[0]} is {value!r}; expected one finite frame rate > 0 (Hz)"
        )
    return float(value.item())


def _read_gender(path, npz) -> str:
    """AMASS stores gender as a 0-d str array (sometimes bytes)."""
    raw = _load(path, npz, "gender").ravel()
    value = raw[0] if raw.size else "unknown"
    return (value.decode() if isinstance(value, bytes) else str(value)).strip().lower()
