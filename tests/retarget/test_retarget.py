"""Retargeting pipeline: body maps, scaling, twist calibration, contacts, quality, bad input, batch."""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import robot_geometry
from stubborn.retarget import batch
from stubborn.retarget.batch import ClipJob, retarget_jobs
from stubborn.retarget.io import clip_name, find_motion_files, read_motion
from stubborn.retarget.io.amass import (
    ROOT_ORIENT_FACING_X,
    SMPL_JOINT_NAMES,
    read_amass,
    smpl_forward_kinematics,
)
from stubborn.retarget.io.bvh import format_bvh, to_human_motion, write_clip
from stubborn.retarget.mapping import contacts as C
from stubborn.retarget.mapping import load_body_map
from stubborn.retarget.mapping.calibration import (
    CalibrationParams,
    aligned_offsets,
    calibrated_offsets,
    turn,
)
from stubborn.retarget.mapping.scaling import chain_scales
from stubborn.retarget.pipeline import RetargetConfig, Retargeter, decimate
from stubborn.retarget.post import CleanupParams
from tests.fixtures.amass_synthetic import (
    make_amass_walk,
    write_shape_npz,
    write_smplh_npz,
    write_smplx_npz,
)
from tests.fixtures.synthetic import make_lafan1_walk
from tests.fixtures.synthetic_variants import make_varied_clip

F, L, U = np.eye(3)


@pytest.fixture(scope="module")
def retargeter():
    return Retargeter()


@pytest.fixture(scope="module")
def walk_human():
    return to_human_motion(make_lafan1_walk(4.0, 30.0, seed=1), name="walk")


def _offset_from_axes(hm_axes) -> np.ndarray:
    """Offset making R_human * offset = I, given the neutral pose's human axes (world directions)."""
    return Q.from_matrix(np.array(hm_axes, dtype=float))  # rows = axes: (R_h)^T


# ---------------------------------------------------------------------------------------------
# Body maps


@pytest.mark.parametrize("name", ["lafan1", "smpl"])
def test_body_maps_load_and_name_real_bodies(name):
    bmap = load_body_map(name)
    robot = robot_geometry()
    for body in bmap.bodies:
        assert body.robot in robot.body_pos
        assert np.isclose(np.linalg.norm(body.offset), 1.0)
    assert {b.foot for b in bmap.bodies if b.foot} == {"left", "right"}


def test_lafan1_offsets_follow_the_documented_convention():
    """HumanMotion frames are (X_file, -Z_file, Y_file); in the neutral pose (file axes) the trunk has
    X up, Y forward, Z left; legs X down, Y forward, Z right; toe X forward, Y up, Z right; arms
    X down, Y back, Z left (forearm: the G1 elbow frame turned 90 deg, a half turn about X)."""
    expected = {
        "pelvis": _offset_from_axes([U, -L, F]),
        "torso_link": _offset_from_axes([U, -L, F]),
        "left_hip_yaw_link": _offset_from_axes([-U, L, F]),
        "right_knee_link": _offset_from_axes([-U, L, F]),
        "left_ankle_roll_link": _offset_from_axes([F, L, U]),
        "left_shoulder_yaw_link": _offset_from_axes([-U, -L, -F]),
        "right_shoulder_yaw_link": _offset_from_axes([-U, -L, -F]),
    }
    offsets = {b.robot: b.offset for b in load_body_map("lafan1").bodies}
    for body, q in expected.items():
        assert abs(np.dot(offsets[body], q)) == pytest.approx(1.0, abs=1e-6), body
    # Forearm/hand: a straight arm hanging (X down, Y back, Z left) gives the G1 elbow frame at
    # +90 deg (x down, y left, z forward).
    elbow = Q.from_matrix(np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]))  # Ry(+90)
    hanging = Q.from_matrix(np.array([-U, -L, -F]).T)
    assert abs(np.dot(Q.mul(hanging, offsets["left_elbow_link"]), elbow)) == pytest.approx(
        1.0, abs=1e-6
    )


def test_smpl_offsets_in_the_t_pose():
    """SMPL zero pose facing +x: every joint frame is the identity; legs/trunk map to the G1's zero
    pose, the arms to the G1's arms raised sideways (shoulder roll +-90 deg, elbow straight)."""
    T = 1
    pos, quat = smpl_forward_kinematics(
        np.zeros((T, 3)), ROOT_ORIENT_FACING_X[None], np.zeros((T, 63))
    )
    assert np.allclose(np.abs(quat[..., 0]), 1.0, atol=1e-9)
    offsets = {b.robot: b.offset for b in load_body_map("smpl").bodies}
    rx = lambda a: Q.from_axis_angle(np.array([a, 0.0, 0.0]))  # noqa: E731
    ry90 = Q.from_axis_angle(np.array([0.0, np.pi / 2, 0.0]))
    assert np.allclose(offsets["pelvis"], [1, 0, 0, 0]) and np.allclose(
        offsets["left_ankle_roll_link"], [1, 0, 0, 0]
    )
    assert abs(np.dot(offsets["left_shoulder_yaw_link"], rx(np.pi / 2))) == pytest.approx(1.0)
    assert abs(np.dot(offsets["right_shoulder_yaw_link"], rx(-np.pi / 2))) == pytest.approx(1.0)
    assert abs(np.dot(offsets["left_elbow_link"], Q.mul(rx(np.pi / 2), ry90))) == pytest.approx(1.0)
    # The raised left arm's G1 frame points its (zero-pose down) -z axis to the body's left.
    arm_down = Q.rotate(offsets["left_shoulder_yaw_link"], np.array([0.0, 0.0, -1.0]))
    assert np.allclose(arm_down, L, atol=1e-9)
    left_hand = pos[0, SMPL_JOINT_NAMES.index("L_Wrist")]
    assert left_hand[1] > 0.4  # and the SMPL left arm is indeed out on the left


def test_missing_mapped_joints_are_named(walk_human, retargeter):
    human = walk_human
    names = [("LeftPalm" if n == "LeftHand" else n) for n in human.joint_names]
    broken = type(human)(**{**human.__dict__, "joint_names": names})
    with pytest.raises(ValueError, match="LeftHand"):
        retargeter.retarget(broken)


# ---------------------------------------------------------------------------------------------
# Scaling and calibration


def test_chain_scales_come_from_segment_lengths(walk_human, tmp_path):
    robot = robot_geometry()
    bmap = load_body_map("lafan1")
    scales = chain_scales(bmap, walk_human, robot)
    # Legs: (hip roll -> knee -> ankle roll of the G1) / (LAFAN1 thigh 43.5 + shin 42.37 cm).
    g1_leg = robot.distance("left_hip_roll_link", "left_knee_link") + robot.distance(
        "left_knee_link", "left_ankle_roll_link"
    )
    assert scales["leg"] == pytest.approx(g1_leg / 0.8587, rel=1e-3)
    assert 0.5 < scales["arm"] < 0.8 and 0.6 < scales["trunk"] < 0.9
    text = bmap.path.read_text().replace('name = "arm"\n', 'name = "arm"\noverride = 0.5\n')
    override = tmp_path / "map.toml"
    override.write_text(text)
    assert chain_scales(load_body_map(override), walk_human, robot)["arm"] == 0.5


def test_twist_flips_are_detected_on_a_leg_convention_mismatch(walk_human):
    """The synthetic walk's leg frames have local Z to the left (real LAFAN1: right): the legs and
    feet are flipped, the trunk and arms (same convention as LAFAN1) are not."""
    offsets, flipped = calibrated_offsets(walk_human, load_body_map("lafan1"))
    assert sorted(flipped) == sorted(
        [
            "left_hip_yaw_link",
            "right_hip_yaw_link",
            "left_knee_link",
            "right_knee_link",
            "left_ankle_roll_link",
            "right_ankle_roll_link",
        ]
    )
    foot = walk_human.index("LeftToe")
    k = [b.robot for b in load_body_map("lafan1").bodies].index("left_ankle_roll_link")
    up = Q.rotate(Q.mul(walk_human.joint_quat_w[:, foot], offsets[k]), np.array([0.0, 0.0, 1.0]))
    assert (up[:, 2] > 0.7).all()  # the corrected foot target is upright


@pytest.mark.parametrize(
    "a, b", [((0.0, 0.0, 1.0), (0.3, -0.2, 0.9)), ((1.0, 2.0, -0.5), (-1.0, -2.0, 0.5))]
)
def test_turn_is_the_smallest_rotation_between_two_directions(a, b):
    a, b = np.array(a), np.array(b)
    q = turn(a, b)
    assert np.allclose(Q.rotate(q, a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
    axis = q[1:] / max(np.linalg.norm(q[1:]), 1e-12)
    assert abs(axis @ a) < 1e-9  # about an axis perpendicular to both: no twist about a
    angle = np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))
    assert np.isclose(np.linalg.norm(Q.log(q)), angle)


def test_torso_offset_turns_the_robot_trunk_onto_the_human_trunk(walk_human):
    """After alignment the G1's waist-to-shoulders line, placed by the torso target, points along
    the human's Spine1-to-shoulders line (on average over the clip); other bodies keep theirs."""
    robot = robot_geometry()
    bmap = load_body_map("lafan1")
    offsets, _ = calibrated_offsets(walk_human, bmap)
    aligned = aligned_offsets(walk_human, bmap, robot, offsets)
    k = [b.robot for b in bmap.bodies].index("torso_link")
    others = np.arange(len(bmap.bodies)) != k
    assert np.array_equal(aligned[others], offsets[others])
    p = walk_human.joint_pos_w
    mid = 0.5 * (p[:, walk_human.index("LeftArm")] + p[:, walk_human.index("RightArm")])
    human = mid - p[:, walk_human.index("Spine1")]
    a = robot.point("torso_link")
    b = robot.point("left_shoulder_roll_link+right_shoulder_roll_link")
    local = robot.body_rot["torso_link"].T @ (b - a)  # the robot trunk in its torso frame
    spine2 = walk_human.joint_quat_w[:, walk_human.index("Spine2")]
    robot_dir = Q.rotate(Q.mul(spine2, aligned[k]), np.broadcast_to(local, human.shape))
    mean_human = Q.rotate(Q.conj(spine2), human).mean(axis=0)
    mean_robot = Q.rotate(Q.conj(spine2), robot_dir).mean(axis=0)
    cos = mean_human @ mean_robot / np.linalg.norm(mean_human) / np.linalg.norm(mean_robot)
    assert cos > 1.0 - 1e-9


def test_alignment_needs_both_bones(tmp_path):
    text = load_body_map("lafan1").path.read_text()
    bad = tmp_path / "map.toml"
    line = next(x for x in text.splitlines(keepends=True) if x.startswith("align_robot"))
    bad.write_text(text.replace(line, ""))
    with pytest.raises(ValueError, match="align_human and align_robot"):
        load_body_map(bad)


# ---------------------------------------------------------------------------------------------
# Contacts


def test_contact_hysteresis():
    params = C.ContactParams()
    height = np.array([0.1, 0.02, 0.04, 0.04, 0.06, 0.04, 0.02])
    speed = np.zeros_like(height)
    # enters below 3 cm, stays up to 5 cm, leaves above it, re-enters only below 3 cm
    assert C.detect(height, speed, params).tolist() == [False, True, True, True, False, False, True]
    assert not C.detect(
        np.zeros(3), np.full(3, 1.0), params
    ).any()  # too fast: sliding, not planted


def test_walk_quality_meets_the_targets(walk_human, retargeter):
    traj, _ = retargeter.retarget(walk_human)
    q = traj.quality
    assert q["joint_limit_violations"] == 0
    assert q["floor_penetration_max_mm"] <= 5.0
    assert q["foot_slide_mean_cm_s"] <= 3.0
    assert q["foot_float_mean_mm"] <= 5.0
    assert q["self_collision_pct"] <= 0.5
    assert q["joint_speed_ratio_max"] <= 1.0
    assert q["target_err_mean_mm"] < 40.0  # the IK reaches its targets
    assert q["keypoint_err_mean_mm"] < 65.0  # independent definition (post/fidelity.py)
    assert q["swing_drag_pct"] <= 10.0
    assert 30 < q["contact_pct"] <= 100


def test_root_lowered_where_a_straight_leg_cannot_reach_its_heel_strike():
    # these varied walks land heels with the knee straight: without lowering the root a heel
    # hangs 10-33 mm (its lowest held sphere) above the floor, 7-22 mm with it (which clip hangs
    # most moves with every change of the targets: three are checked). The cleanup pass on its
    # own, the interaction mesh off: with it on, the lowered root costs seed 0 some slide
    # (1.94 -> 2.49 cm/s; seeds 2 / 3: 1.57 -> 1.46, 1.50 -> 1.45)
    config = RetargetConfig()
    config = dataclasses.replace(config, ik=dataclasses.replace(config.ik, mesh_weight=0.0))
    lowers = Retargeter(config)
    never_lowers = Retargeter(dataclasses.replace(config, cleanup=CleanupParams(reach_passes=0)))
    hanging = []
    for seed in (0, 2, 3):
        human = to_human_motion(make_varied_clip(5.0, 30.0, seed=seed), name="reach")
        unlowered = never_lowers.retarget(human)[0].quality
        lowered = lowers.retarget(human)[0].quality
        hanging.append(unlowered["foot_float_max_mm"])
        assert lowered["foot_float_max_mm"] < unlowered["foot_float_max_mm"] - 1.0
        assert lowered["floor_penetration_max_mm"] < 1.0  # URDF meshes; the lift tolerates 0.5 mm
        assert lowered["foot_slide_mean_cm_s"] <= unlowered["foot_slide_mean_cm_s"]
    assert max(hanging) > 4.5


def test_fast_upper_body_keeps_hands_out_of_the_torso(retargeter):
    human = to_human_motion(make_varied_clip(4.0, 30.0, seed=3), name="varied")
    traj, _ = retargeter.retarget(human)
    assert traj.quality["self_collision_pct"] <= 0.5
    assert traj.quality["joint_speed_ratio_max"] <= 1.0
    assert traj.quality["joint_limit_violations"] == 0


def test_decimation_of_fast_sources(walk_human):
    fast = type(walk_human)(**{**walk_human.__dict__, "fps": 120.0})
    slow = decimate(fast, 60.0)
    assert slow.fps == 60.0 and slow.num_frames == (fast.num_frames + 1) // 2
    assert decimate(walk_human, 60.0) is walk_human


# ---------------------------------------------------------------------------------------------
# Files, bad input, batches


def _good_bvh(path: Path, seconds: float = 2.0, seed: int = 1) -> Path:
    write_clip(path, make_lafan1_walk(seconds, 30.0, seed=seed))
    return path


def _bad_files(folder: Path) -> dict[str, str]:
    """Broken BVH files -> a fragment their error message must contain."""
    text = _good_bvh(folder / "tmp.bvh").read_text()
    (folder / "tmp.bvh").unlink()
    lines = text.splitlines()
    first = lines.index("MOTION") + 3
    bad = {}
    (folder / "truncated.bvh").write_text(text[: int(len(text) * 0.6)])
    bad["truncated"] = "truncated"
    short = lines.copy()
    short[first + 5] = " ".join(short[first + 5].split()[:-1])
    (folder / "channels.bvh").write_text("\n".join(short) + "\n")
    bad["channels"] = "frame 5"
    nan = lines.copy()
    values = nan[first + 7].split()
    values[10] = "nan"
    nan[first + 7] = " ".join(values)
    (folder / "nan.bvh").write_text("\n".join(nan) + "\n")
    bad["nan"] = "frame 7"
    zero = [("Frames: 0" if line.startswith("Frames:") else line) for line in lines[:first]]
    (folder / "zero.bvh").write_text("\n".join(zero) + "\n")
    bad["zero"] = "zero frames"
    (folder / "nojoint.bvh").write_text(text.replace("JOINT LeftHand", "JOINT LeftPalm"))
    bad["nojoint"] = "LeftHand"
    (folder / "notbvh.bvh").write_text("this is a text file, not motion capture\n")
    bad["notbvh"] = "not a BVH file"
    frames = [("Frames: 99" if line.startswith("Frames:") else line) for line in lines]
    (folder / "frames.bvh").write_text("\n".join(frames) + "\n")
    bad["frames"] = "Frames:"
    return bad


def test_bad_files_fail_alone_with_a_clear_reason(tmp_path):
    bad = _bad_files(tmp_path)
    _good_bvh(tmp_path / "good.bvh")
    files = find_motion_files([tmp_path])
    jobs = [ClipJob(f, clip_name(f, root)) for f, root in files]
    results = {r.job.name: r for r in retarget_jobs(jobs, RetargetConfig(), 50.0, workers=1)}
    assert results["good"].status == "ok" and results["good"].frames["joint_pos"].shape[1] == 29
    for name, fragment in bad.items():
        res = results[name]
        assert res.status == "failed", name
        assert f"{name}.bvh" in res.error and fragment in res.error, (name, res.error)
    assert results["channels"].frame == 5 and results["nan"].frame == 7


def test_sources_find_files_recursively_and_name_clips(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    _good_bvh(tmp_path / "a" / "b" / "walk1_subject1.bvh")
    (tmp_path / "a" / "notes.txt").write_text("x")
    files = find_motion_files([tmp_path])
    assert [clip_name(f, root) for f, root in files] == ["a/b/walk1_subject1"]
    single = tmp_path / "a" / "b" / "walk1_subject1.bvh"
    assert clip_name(*find_motion_files([single])[0]) == "walk1_subject1"
    with pytest.raises(FileNotFoundError):
        find_motion_files([tmp_path / "missing"])


def test_one_clip_naming_rule(tmp_path):
    """Below the folder as given (a linked file keeps its place), else resolved, else the stem."""
    for folder in ("lib/walks", "lib/CMU", "elsewhere"):
        (tmp_path / folder).mkdir(parents=True)
    target = _good_bvh(tmp_path / "elsewhere" / "walk1_subject1.bvh")
    link = tmp_path / "lib" / "walks" / "linked.bvh"
    link.symlink_to(target)
    assert clip_name(link, tmp_path / "lib") == "walks/linked"
    assert clip_name(target, tmp_path / "lib") == "walk1_subject1"
    assert clip_name(target) == "walk1_subject1"
    npz = write_smplh_npz(
        tmp_path / "lib" / "CMU" / "01_01_poses.npz", *make_amass_walk(1.0, 30.0), fps=30.0
    )
    assert (
        read_amass(npz, root_dir=tmp_path / "lib").name
        == clip_name(npz, tmp_path / "lib")
        == "CMU/01_01_poses"
    )


def test_every_output_constant_is_in_the_run_record(walk_human):
    """The record a library stores is asdict(RetargetConfig): its fields decide the output."""
    record = dataclasses.asdict(RetargetConfig())
    assert (
        record["contact"]["planted_percentile"] == 5.0
        and record["calibration"]["flip_below"] == -0.3
    )
    assert record["cleanup"]["replant"]["iterations"] == 3 and record["ik"]["backtracks"] == 4
    assert record["source"]["max_angular_speed"] == 40.0 and record["source"]["repair"]
    flip_all = RetargetConfig(
        calibration=CalibrationParams(flip_below=2.0)
    )  # every cosine is below 2
    bmap = load_body_map("lafan1")
    _, flipped = calibrated_offsets(walk_human, bmap, flip_all.calibration)
    assert len(flipped) == len(bmap.bodies)


def test_amass_files_go_through_the_same_pipeline(tmp_path):
    walk = make_amass_walk(2.0, 120.0)
    (tmp_path / "CMU" / "01").mkdir(parents=True)
    write_smplh_npz(
        tmp_path / "CMU" / "01" / "01_01_poses.npz",
        walk.trans,
        walk.root_orient,
        walk.pose_body,
        120.0,
    )
    write_smplx_npz(
        tmp_path / "CMU" / "01" / "01_02_stageii.npz",
        walk.trans,
        walk.root_orient,
        walk.pose_body,
        120.0,
    )
    write_shape_npz(tmp_path / "CMU" / "01" / "shape.npz")
    files = find_motion_files([tmp_path])
    jobs = [ClipJob(f, clip_name(f, root)) for f, root in files]
    results = {r.job.name: r for r in retarget_jobs(jobs, RetargetConfig(), 50.0, workers=1)}
    assert results["CMU/01/shape"].status == "skipped"
    for name in ("CMU/01/01_01_poses", "CMU/01/01_02_stageii"):
        res = results[name]
        assert res.status == "ok", res.error
        q = res.traj.quality
        # solved at 60 Hz (decimated from 120 before the IK), returned at the library's rate
        assert res.traj.fps == 50.0 and res.traj.source_fps == 120.0
        assert q["twist_flips"] == 0 and q["joint_limit_violations"] == 0
        assert q["source_repaired_frames"] == 0  # 120 Hz SMPL motion: nothing to repair
        assert q["floor_penetration_max_mm"] <= 5.0 and q["foot_slide_mean_cm_s"] <= 3.0
    np.testing.assert_allclose(
        results["CMU/01/01_01_poses"].traj.joint_pos, results["CMU/01/01_02_stageii"].traj.joint_pos
    )


def test_worker_processes_give_the_same_library_rows(tmp_path):
    jobs = [ClipJob(_good_bvh(tmp_path / f"w{i}.bvh", 1.5, seed=i + 1), f"w{i}") for i in range(2)]
    one = list(retarget_jobs(jobs, RetargetConfig(), 50.0, workers=1))
    two = list(retarget_jobs(jobs, RetargetConfig(), 50.0, workers=2))
    assert [r.job.name for r in two] == ["w0", "w1"]
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a.frames["body_pos_w"], b.frames["body_pos_w"])


def test_read_motion_forces_a_format(tmp_path):
    path = _good_bvh(tmp_path / "walk.motion")
    assert read_motion(path, "w", "bvh").num_frames == 60
    with pytest.raises(ValueError, match="unknown motion format"):
        read_motion(path, "w")
    assert "MOTION" in format_bvh(
        ["Hips"], np.array([-1]), np.zeros((1, 3)), [("Xposition",)], 0.1, np.zeros((1, 1))
    )


def test_placo_backend_gives_a_clean_trajectory(walk_human):
    traj, _ = Retargeter(RetargetConfig(solver="placo")).retarget(walk_human)
    q = traj.quality
    assert q["joint_limit_violations"] == 0 and q["joint_speed_ratio_max"] <= 1.0
    assert q["floor_penetration_max_mm"] <= 5.0 and q["foot_slide_mean_cm_s"] <= 3.0
    assert q["target_err_mean_mm"] < 40.0 and q["keypoint_err_mean_mm"] < 65.0


@pytest.mark.skipif(
    "fork" not in mp.get_all_start_methods(), reason="the patch reaches forked workers"
)
def test_a_worker_that_dies_fails_its_clip_and_the_others_go_on(tmp_path, monkeypatch):
    """A worker killed mid-clip (as for memory) loses that clip only; the pool does not hang."""
    real = batch._Worker.__call__

    def call(self, job):
        if job.name == "crash":
            os.kill(os.getpid(), signal.SIGKILL)
        return real(self, job)

    monkeypatch.setattr(batch._Worker, "__call__", call)
    names = ["w0", "crash", "w1"]
    jobs = [
        ClipJob(_good_bvh(tmp_path / f"{n}.bvh", 1.0, seed=i + 1), n) for i, n in enumerate(names)
    ]
    results = list(retarget_jobs(jobs, RetargetConfig(), 50.0, workers=2))
    assert [r.job.name for r in results] == names
    assert [r.status for r in results] == ["ok", "failed", "ok"]
    assert "worker process" in results[1].error and "died" in results[1].error
