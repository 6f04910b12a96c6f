"""AMASS reading and built-in SMPL FK: frame conventions, both file layouts, bad input, synthetic walk."""

from __future__ import annotations

import importlib.util
import tempfile
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from stubborn.motionlib import quat
from stubborn.retarget.io import MotionFileError
from stubborn.retarget.io.amass import (
    PELVIS_REST_C,
    R_C,
    ROOT_ORIENT_FACING_X,
    ROOT_ORIENT_Z_UP,
    SMPL_JOINT_NAMES,
    SMPL_PARENTS,
    NotAMotionError,
    is_amass_motion,
    read_amass,
    smpl_forward_kinematics,
)
from tests.fixtures.amass_synthetic import (
    FOOT_JOINT_HEIGHT,
    make_amass_walk,
    write_shape_npz,
    write_smplh_npz,
    write_smplx_npz,
)

J = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}
WRITERS = {"amass-smplh": write_smplh_npz, "amass-smplx": write_smplx_npz}


def _zero_pose(root_orient: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FK of one frame of the zero body pose at trans 0: joint_pos (22, 3), joint_quat (22, 4)."""
    pos, q = smpl_forward_kinematics(np.zeros((1, 3)), root_orient[None], np.zeros((1, 63)))
    return pos[0], q[0]


def _body_axes(pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit (forward, left, up) of a posed body from its hips and spine; forward = left x up."""
    left = pos[J["L_Hip"]] - pos[J["R_Hip"]]
    up = pos[J["Head"]] - pos[J["Pelvis"]]
    forward = np.cross(left, up)
    return tuple(v / np.linalg.norm(v) for v in (forward, left, up))


def _yawed(root_orient: np.ndarray, angle: float) -> np.ndarray:
    """root_orient with an extra rotation by angle (rad) about world z."""
    return (Rotation.from_rotvec([0.0, 0.0, angle]) * Rotation.from_rotvec(root_orient)).as_rotvec()


def _assert_same_rotations(a: np.ndarray, b: np.ndarray, atol: float = 1e-9) -> None:
    np.testing.assert_allclose(np.abs(np.sum(a * b, axis=-1)), 1.0, atol=atol)


def _write(path: Path, **arrays) -> Path:
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


# --- frame conventions -------------------------------------------------------------------------------


def test_zero_pose_with_amass_upright_root_stands_upright_facing_minus_y():
    pos, q = _zero_pose(ROOT_ORIENT_Z_UP)
    z = pos[:, 2]
    assert z[J["Head"]] > z[J["Neck"]] > z[J["Spine3"]] > z[J["Pelvis"]]
    for side in "LR":
        chain = [J["Pelvis"]] + [J[f"{side}_{part}"] for part in ("Hip", "Knee", "Ankle", "Foot")]
        assert np.all(np.diff(z[chain]) < 0)
    forward, left, up = _body_axes(pos)
    np.testing.assert_allclose(up, [0, 0, 1], atol=0.1)
    # +90 deg about x alone maps canonical y (up) to z and canonical z (forward) to -y.
    np.testing.assert_allclose(forward, [0, -1, 0], atol=0.1)
    np.testing.assert_allclose(left, [1, 0, 0], atol=0.1)
    _assert_same_rotations(q, quat.from_yaw(np.full(22, -np.pi / 2)))


def test_root_orient_facing_x_gives_identity_joint_frames():
    # R_C^T is 120 deg about (1, 1, 1), the same as +90 deg about x followed by +90 deg about z.
    np.testing.assert_allclose(
        ROOT_ORIENT_FACING_X, np.full(3, 2 * np.pi / 3 / np.sqrt(3)), atol=1e-12
    )
    np.testing.assert_allclose(
        ROOT_ORIENT_FACING_X, _yawed(ROOT_ORIENT_Z_UP, np.pi / 2), atol=1e-12
    )
    pos, q = _zero_pose(ROOT_ORIENT_FACING_X)
    _assert_same_rotations(q, np.tile([1.0, 0, 0, 0], (22, 1)))
    forward, left, up = _body_axes(pos)
    np.testing.assert_allclose(forward, [1, 0, 0], atol=0.1)
    np.testing.assert_allclose(left, [0, 1, 0], atol=0.1)
    assert pos[J["L_Hip"], 1] > pos[J["Pelvis"], 1] > pos[J["R_Hip"], 1]
    arm_span = pos[[J["L_Wrist"], J["R_Wrist"]], 1] - pos[J["Pelvis"], 1]
    assert arm_span[0] > 0.6 and arm_span[1] < -0.6  # T-pose arms stretched to the sides
    for side in "LR":  # toes point forward
        assert pos[J[f"{side}_Foot"], 0] - pos[J[f"{side}_Ankle"], 0] > 0.1


@pytest.mark.parametrize(
    "base, facing_after, left_after",
    [(ROOT_ORIENT_FACING_X, [0, 1, 0], [-1, 0, 0]), (ROOT_ORIENT_Z_UP, [1, 0, 0], [0, 1, 0])],
)
def test_extra_root_yaw_turns_the_body_counterclockwise(base, facing_after, left_after):
    pos, q = _zero_pose(_yawed(base, np.pi / 2))
    forward, left, up = _body_axes(pos)
    np.testing.assert_allclose(forward, facing_after, atol=0.1)
    np.testing.assert_allclose(left, left_after, atol=0.1)
    np.testing.assert_allclose(up, [0, 0, 1], atol=0.1)
    _, q_base = _zero_pose(base)
    _assert_same_rotations(q, quat.mul(quat.from_yaw(np.pi / 2), q_base))


def test_root_rotates_about_the_pelvis_joint():
    rng = np.random.default_rng(0)
    trans = rng.uniform(-2, 2, (50, 3))
    pos, _ = smpl_forward_kinematics(
        trans, rng.uniform(-3, 3, (50, 3)), rng.uniform(-1, 1, (50, 63))
    )
    np.testing.assert_allclose(pos[:, 0], trans + PELVIS_REST_C, atol=1e-12)


def test_upright_pelvis_is_0_03_above_trans_and_feet_0_92_below_it():
    # So a standing clip's trans_z of ~0.9 m (pelvis height ~0.93 m) puts the feet on z = 0.
    pos, _ = _zero_pose(ROOT_ORIENT_Z_UP)
    drop = pos[J["Pelvis"], 2] - pos[[J["L_Foot"], J["R_Foot"]], 2]
    np.testing.assert_allclose(pos[J["Pelvis"], 2], PELVIS_REST_C[2])
    assert np.all((drop > 0.9) & (drop < 0.94))


# --- the reader -------------------------------------------------------------------------------------


@st.composite
def _motions(draw):
    n = draw(st.integers(1, 6))
    angles = st.floats(-np.pi, np.pi, allow_nan=False)
    return (
        draw(arrays(np.float64, (n, 3), elements=st.floats(-5, 5, allow_nan=False))),
        draw(arrays(np.float64, (n, 3), elements=angles)),
        draw(arrays(np.float64, (n, 63), elements=angles)),
        draw(st.floats(1.0, 500.0)),
    )


@settings(max_examples=25, deadline=None)
@given(_motions())
def test_reader_properties_on_random_motions_of_both_layouts(motion):
    trans, root_orient, pose_body, fps = motion
    with tempfile.TemporaryDirectory() as tmp:
        read = {
            fmt: read_amass(writer(Path(tmp) / f"{fmt}.npz", trans, root_orient, pose_body, fps))
            for fmt, writer in WRITERS.items()
        }
    for fmt, m in read.items():
        assert m.source_format == fmt and m.fps == fps and m.num_frames == len(trans)
        assert m.joint_pos_w.shape == (len(trans), 22, 3) and m.joint_quat_w.shape == (
            len(trans),
            22,
            4,
        )
        np.testing.assert_allclose(np.linalg.norm(m.joint_quat_w, axis=-1), 1.0, atol=1e-12)
        np.testing.assert_allclose(m.joint_pos_w[:, 0], trans + PELVIS_REST_C, atol=1e-12)
        p, j = SMPL_PARENTS[1:], np.arange(1, 22)
        # Rigid segments: each child sits at its rest offset in its parent's (robot-axes) frame ...
        expected = m.joint_pos_w[:, p] + quat.rotate(m.joint_quat_w[:, p], m.rest_offsets[j])
        np.testing.assert_allclose(m.joint_pos_w[:, j], expected, atol=1e-9)
        # ... and is rotated from its parent by its own pose, seen in robot axes (R_C^T pose).
        relative = quat.mul(quat.conj(m.joint_quat_w[:, p]), m.joint_quat_w[:, j])
        _assert_same_rotations(
            relative, quat.from_axis_angle(pose_body.reshape(-1, 21, 3) @ R_C), atol=1e-7
        )
    np.testing.assert_allclose(
        read["amass-smplh"].joint_pos_w, read["amass-smplx"].joint_pos_w, atol=1e-12
    )
    _assert_same_rotations(read["amass-smplh"].joint_quat_w, read["amass-smplx"].joint_quat_w)


def test_motion_fields_name_and_skeleton(tmp_path):
    walk = make_amass_walk(1.0, 30.0)
    path = tmp_path / "CMU" / "01" / "01_01_poses.npz"
    path.parent.mkdir(parents=True)
    write_smplh_npz(path, *walk, fps=120.0, betas=np.arange(16) / 10, gender="female")
    m = read_amass(path, root_dir=tmp_path)
    assert m.name == "CMU/01/01_01_poses"
    assert read_amass(path).name == "01_01_poses"
    assert read_amass(path, root_dir=tmp_path / "elsewhere").name == "01_01_poses"
    assert m.source_file == str(path) and m.fps == 120.0
    assert m.joint_names == SMPL_JOINT_NAMES and m.parents.tolist() == SMPL_PARENTS.tolist()
    assert m.meta["gender"] == "female"
    np.testing.assert_allclose(m.meta["betas"], np.arange(16) / 10)
    np.testing.assert_allclose(
        m.rest_offsets[J["L_Knee"]], [-0.0045, 0.0343, -0.3752]
    )  # SMPL mean shape


def test_fps_from_both_spellings(tmp_path):
    walk = make_amass_walk(0.5, 30.0)
    assert read_amass(write_smplh_npz(tmp_path / "h.npz", *walk, fps=120.0)).fps == 120.0
    assert read_amass(write_smplx_npz(tmp_path / "x.npz", *walk, fps=59.94)).fps == 59.94
    # The other layout's spelling is accepted too.
    poses = np.concatenate(
        [walk.root_orient, walk.pose_body, np.zeros((len(walk.trans), 90))], axis=1
    )
    swapped = _write(
        tmp_path / "s.npz", poses=poses, trans=walk.trans, mocap_frame_rate=np.array(50.0)
    )
    assert read_amass(swapped).fps == 50.0


def test_smplx_uses_pose_body_and_poses_only_files(tmp_path):
    walk = make_amass_walk(0.5, 30.0)
    reference = read_amass(write_smplh_npz(tmp_path / "h.npz", *walk, fps=30.0))
    stage2 = dict(np.load(write_smplx_npz(tmp_path / "x.npz", *walk, fps=30.0)))
    stage2["poses"] = np.zeros_like(stage2["poses"])  # a disagreeing `poses` must be ignored
    m = read_amass(_write(tmp_path / "x2.npz", **stage2))
    np.testing.assert_allclose(m.joint_pos_w, reference.joint_pos_w, atol=1e-12)
    poses_only = {k: stage2[k] for k in ("trans", "mocap_frame_rate")}
    hands_face = np.zeros((len(walk.trans), 99))
    poses_only["poses"] = np.concatenate([walk.root_orient, walk.pose_body, hands_face], axis=1)
    m = read_amass(_write(tmp_path / "x3.npz", **poses_only))
    assert m.source_format == "amass-smplx"
    np.testing.assert_allclose(m.joint_pos_w, reference.joint_pos_w, atol=1e-12)


def test_shape_npz_is_not_a_motion(tmp_path):
    shape = write_shape_npz(tmp_path / "shape.npz", gender="male")
    motion = write_smplh_npz(tmp_path / "m.npz", *make_amass_walk(0.2, 30.0), fps=30.0)
    assert not is_amass_motion(shape) and is_amass_motion(motion)
    assert not is_amass_motion(tmp_path / "missing.npz")
    with pytest.raises(NotAMotionError, match="shape.npz") as err:
        read_amass(shape)
    assert isinstance(err.value, MotionFileError) and "skip" in str(err.value)


def _smplh(n: int = 10, **override) -> dict:
    walk = make_amass_walk(n / 30.0, 30.0)
    arrays = {
        "poses": np.concatenate([walk.root_orient, walk.pose_body, np.zeros((n, 90))], axis=1),
        "trans": walk.trans,
        "mocap_framerate": np.array(30.0),
        "betas": np.zeros(16),
        "gender": np.array("male"),
    }
    arrays.update(override)
    return {k: v for k, v in arrays.items() if v is not None}


def _with_bad(key: str, frame: int, value: float, base: dict | None = None) -> dict:
    arrays = base or _smplh()
    bad = arrays[key].copy()
    bad[frame, 1] = value
    return {**arrays, key: bad}


BAD_NPZ = {
    "missing trans": (_smplh(trans=None), "trans"),
    "missing pose_body": (
        {"root_orient": np.zeros((4, 3)), "trans": np.zeros((4, 3))},
        "pose_body",
    ),
    "missing frame rate": (_smplh(mocap_framerate=None), "mocap_framerate"),
    "frame rate 0": (_smplh(mocap_framerate=np.array(0.0)), "mocap_framerate"),
    "frame rate nan": (_smplh(mocap_framerate=np.array(np.nan)), "mocap_framerate"),
    "frame rate inf": (_smplh(mocap_framerate=np.array(np.inf)), "mocap_framerate"),
    "frame rate text": (_smplh(mocap_framerate=np.array("fast")), "mocap_framerate"),
    "pose width 72": (_smplh(poses=np.zeros((10, 72))), "width 72"),
    "pose_body width 60": (
        {
            "root_orient": np.zeros((4, 3)),
            "pose_body": np.zeros((4, 60)),
            "trans": np.zeros((4, 3)),
        },
        "pose_body",
    ),
    "poses 1-d": (_smplh(poses=np.zeros(156)), "poses"),
    "nan pose": (_with_bad("poses", 3, np.nan), "frame 3: NaN or Inf in poses"),
    "inf trans": (_with_bad("trans", 5, np.inf), "frame 5: NaN or Inf in trans"),
    "first bad frame": (
        _with_bad("poses", 4, np.nan, _with_bad("trans", 2, -np.inf)),
        "frame 2: NaN or Inf in trans",
    ),
    "nan pose_body": (
        {
            "root_orient": np.zeros((4, 3)),
            "pose_body": np.full((4, 63), np.nan),
            "trans": np.zeros((4, 3)),
            "mocap_frame_rate": np.array(30.0),
        },
        "frame 0: NaN or Inf in pose_body",
    ),
    "zero frames": (_smplh(poses=np.zeros((0, 156)), trans=np.zeros((0, 3))), "no frames"),
    "frame counts differ": (_smplh(trans=np.zeros((9, 3))), "frame counts"),
    "pickled gender": (_smplh(gender=np.array([{"a": 1}], dtype=object)), "gender"),
}


@pytest.mark.parametrize("case", list(BAD_NPZ))
def test_bad_npz_raises_naming_the_file(tmp_path, case):
    arrays, fragment = BAD_NPZ[case]
    path = _write(tmp_path / "clip_poses.npz", **arrays)
    with pytest.raises(MotionFileError, match=fragment) as err:
        read_amass(path)
    assert str(path) in str(err.value) and not isinstance(err.value, NotAMotionError)


def test_bad_values_in_unused_hand_poses_are_ignored(tmp_path):
    arrays = _smplh()
    arrays["poses"][:, 66:] = np.nan
    assert read_amass(_write(tmp_path / "clip_poses.npz", **arrays)).num_frames == 10


def _truncated_zip(path: Path) -> None:
    _write(path, **_smplh())
    path.write_bytes(path.read_bytes()[:200])


def _write_npy(p):
    with open(p, "wb") as f:  # np.save(path) would append ".npy" to the name
        np.save(f, np.zeros(3))


NOT_NPZ = {
    "text": lambda p: p.write_text("this is not an npz\n"),
    "empty": lambda p: p.write_bytes(b""),
    "npy": _write_npy,
    "truncated zip": _truncated_zip,
    "zip of other files": lambda p: zipfile.ZipFile(p, "w").close(),
}


@pytest.mark.parametrize("case", list(NOT_NPZ))
def test_not_an_npz_raises_naming_the_file(tmp_path, case):
    path = tmp_path / "clip_poses.npz"
    NOT_NPZ[case](path)
    with pytest.raises(MotionFileError) as err:
        read_amass(path)
    assert str(path) in str(err.value)
    assert not is_amass_motion(path)


def test_missing_file_raises_naming_it(tmp_path):
    with pytest.raises(MotionFileError, match="missing.npz"):
        read_amass(tmp_path / "missing.npz")


@pytest.mark.skipif(
    importlib.util.find_spec("smplx") is not None, reason="smplx here, but no body model"
)
def test_body_model_path_needs_smplx(tmp_path):
    path = write_smplh_npz(tmp_path / "m.npz", *make_amass_walk(0.2, 30.0), fps=30.0)
    with pytest.raises(ImportError, match="smplx"):
        read_amass(path, body_model_path=tmp_path / "models")


# --- the synthetic walk -----------------------------------------------------------------------------


@pytest.mark.parametrize("heading", [0.0, 2.0])
def test_synthetic_walk_keeps_feet_on_the_ground_and_walks_forward(tmp_path, heading):
    fps, seconds = 60.0, 3.0
    walk = make_amass_walk(seconds, fps, heading=heading)
    m = read_amass(write_smplx_npz(tmp_path / "walk.npz", *walk, fps=fps))
    feet = m.joint_pos_w[:, [J["L_Foot"], J["R_Foot"]]]
    lower = feet[:, :, 2].min(axis=1)
    np.testing.assert_allclose(lower, FOOT_JOINT_HEIGHT, atol=1e-9)  # one foot down every frame
    assert feet[:, :, 2].max() > 0.1  # and the other one swings clear
    pelvis_z = m.joint_pos_w[:, J["Pelvis"], 2]
    assert pelvis_z.min() > 0.85 and pelvis_z.max() < 1.0
    direction = np.array([np.cos(heading), np.sin(heading)])
    travelled = (m.joint_pos_w[-1, 0, :2] - m.joint_pos_w[0, 0, :2]) @ direction
    assert 0.8 < travelled / seconds < 1.3
    forward, left, up = _body_axes(m.joint_pos_w[0])
    np.testing.assert_allclose(forward[:2], direction, atol=0.1)
    # The foot on the ground does not slide (mean horizontal speed, m/s).
    down = feet[:, :, 2].argmin(axis=1)[:-1]
    slide = (
        np.linalg.norm(np.diff(feet[:, :, :2], axis=0)[np.arange(len(down)), down], axis=-1) * fps
    )
    assert slide.mean() < 0.05
