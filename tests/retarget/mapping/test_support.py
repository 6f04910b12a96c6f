"""Support above the floor: box detection, feet planted on the box, flat_ground in the library,
start frames only on flat ground, schema-1 libraries, the render's stick figure and boxes."""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path

import h5py
import mink
import mujoco
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.motionlib import quat as Q
from stubborn.motionlib.library import LibraryWriter, MotionLibrary
from stubborn.motionlib.robot import place_boxes, robot_geometry, urdf_collision_model
from stubborn.retarget.ik import IKParams, MinkIK
from stubborn.retarget.io.bvh import to_human_motion
from stubborn.retarget.mapping import SupportBox, SupportParams, build_targets
from stubborn.retarget.mapping import contacts as C
from stubborn.retarget.mapping.support import _trim_overlaps, estimate_support, human_clear
from stubborn.retarget.pipeline import Retargeter
from stubborn.retarget.post.fidelity import LAFAN1_KEYPOINTS, FidelityParams, GeometryScanner
from stubborn.trainer.env.sampling import AdaptiveSampler, AdaptiveSamplingCfg, valid_starts
from tests.fixtures.box_step import make_box_step
from tests.fixtures.synthetic import make_lafan1_walk

BOX = 0.5  # m, human
ON, OFF, RAMP = 2.5, 5.5, 0.3  # s


@pytest.fixture(scope="module")
def retargeter():
    return Retargeter()


@pytest.fixture(scope="module")
def step(retargeter):
    human = to_human_motion(make_box_step(box_height=BOX, on=ON, off=OFF, ramp=RAMP), "box_step")
    targets = build_targets(human, retargeter.body_map(human), retargeter.robot)
    traj, _ = retargeter.retarget(human)
    return human, targets, traj


def _sole_bottom(retargeter, traj, foot):
    """(T,) m lowest point of a foot's contact spheres."""
    robot = retargeter.robot
    sole = robot.soles[foot]
    pos, quat = retargeter.replant.fk(traj.root_pos, traj.root_quat, traj.joint_pos)
    b = robot.model.body(sole.body).id - 1
    T = traj.num_frames
    return (
        np.min(
            [
                (pos[:, b] + Q.rotate(quat[:, b], np.broadcast_to(c, (T, 3))))[:, 2]
                for c in sole.centres
            ],
            axis=0,
        )
        - sole.radius
    )


def test_box_is_detected_at_its_height(step):
    human, targets, _ = step
    boxes = targets.support.boxes
    assert len(boxes) == 1
    box = boxes[0]
    assert box.top_human == pytest.approx(BOX, abs=0.02)
    assert box.top == pytest.approx(BOX * targets.scales["leg"], rel=0.15)  # scaled to the robot
    t = np.arange(human.num_frames) / human.fps
    first, last = min(a for a, _ in box.segments), max(b for _, b in box.segments)
    assert t[first] >= ON + RAMP and t[last - 1] <= OFF


def test_flat_ground_false_on_the_box_only(step):
    human, targets, _ = step
    t = np.arange(human.num_frames) / human.fps
    flat = targets.support.flat_ground
    assert not flat[(t > ON + RAMP) & (t < OFF)].any()
    margin = SupportParams().flat_margin
    assert flat[(t < ON - margin - 0.1) | (t > OFF + RAMP + margin + 0.1)].all()


def test_a_still_raised_foot_over_a_lower_body_is_no_support(retargeter, step):
    """The box step's stand on the box, with a joint other than the feet below them (a knee on
    the floor, feet held up behind): nothing to stand on; with the body above the feet, the box."""
    human = step[0]
    bmap = retargeter.body_map(human)
    track = {k: human.joint_pos_w[:, human.index(j)] for k, j in bmap.contact.items()}
    params = C.ContactParams()
    planted = {
        part: C.planted_height([track[f"{f}_{part}"] for f in ("left", "right")], human.fps, params)
        for part in ("heel", "toe")
    }
    args = (track, track, planted, planted, human.fps)
    T = human.num_frames
    assert len(estimate_support(*args).boxes) == 1
    assert len(estimate_support(*args, body_low=np.full(T, 10.0)).boxes) == 1
    assert estimate_support(*args, body_low=np.zeros(T)).boxes == []


def test_no_box_on_a_flat_walk(retargeter):
    human = to_human_motion(make_lafan1_walk(6.0), "walk")
    support = build_targets(human, retargeter.body_map(human), retargeter.robot).support
    assert support.boxes == [] and support.flat_ground.all()


def test_robot_feet_stand_on_the_box(retargeter, step):
    human, targets, traj = step
    top = targets.support.boxes[0].top
    for foot in ("left", "right"):
        on_box = targets.contact[foot] & (targets.ground_height(foot) > 0)
        assert on_box.sum() > 30
        bottom = _sole_bottom(retargeter, traj, foot)[on_box]
        # on the box top, not pulled down to the floor (nor floating above it)
        assert np.abs(bottom - top).max() < 0.01, np.abs(bottom - top).max()
    assert traj.quality["support_boxes"] == 1.0 and traj.quality["foot_float_max_mm"] < 10.0


def test_without_support_the_feet_on_the_box_are_not_planted(retargeter, step):
    """Without support detection (the behaviour before it) no contact is found on the box, so
    the feet there are neither held still nor held on a surface."""
    human, targets, _ = step
    flat = build_targets(
        human,
        retargeter.body_map(human),
        retargeter.robot,
        support_params=SupportParams(enabled=False),
    )
    assert flat.support.boxes == [] and flat.support.flat_ground.all()
    for foot in ("left", "right"):
        on_box = targets.contact[foot] & (targets.ground_height(foot) > 0)
        assert not flat.contact[foot][on_box].any()


@pytest.fixture(scope="module")
def library(step, tmp_path_factory):
    _, _, traj = step
    path = tmp_path_factory.mktemp("support") / "lib.h5"
    with LibraryWriter(path) as w:
        w.add(traj)
        w.add(
            replace(
                traj, name="walk_copy", flat_ground=None, support_boxes=[], source_keypoints=None
            )
        )
    return path


def test_library_stores_flat_ground_boxes_and_skeleton(library, step):
    _, targets, traj = step
    lib = MotionLibrary.open(library)
    assert lib.schema_version == 2
    c = lib.clip("box_step")
    t = np.arange(c.length) / lib.fps
    flat = lib.flat_ground[c.start : c.stop]
    assert not flat[(t > ON + RAMP) & (t < OFF)].any() and flat[t < 1.5].all()
    assert lib.flat_ground[lib.clip("walk_copy").start :].all()  # a clip without support: all flat
    assert len(c.support) == 1 and c.support[0]["top"] == pytest.approx(
        targets.support.boxes[0].top
    )
    kp = lib.source_keypoints("box_step")
    assert kp.shape == (c.length, len(targets.source_keypoint_names), 3)
    assert lib.source_keypoint_names == list(targets.source_keypoint_names)
    # the stored skeleton is the scaled source: its left ankle stands on the box in the middle
    ankle = lib.source_keypoint_names.index("left_ankle_roll_link")
    mid = (t > ON + RAMP) & (t < OFF)
    assert kp[mid, ankle, 2].min() > c.support[0]["top"]
    assert lib.source_keypoints("walk_copy") is None


def test_sampler_never_starts_on_a_box_by_default(library):
    lib = MotionLibrary.open(library, fields=())
    frames_left = torch.as_tensor(lib.frames_left)
    gen = torch.Generator().manual_seed(0)
    mask = valid_starts(frames_left, lib.flat_ground, AdaptiveSamplingCfg())
    t0 = AdaptiveSampler(lib.num_frames, AdaptiveSamplingCfg(), valid_start_mask=mask).sample(
        20000, gen
    )
    assert lib.flat_ground[t0.numpy()].all()
    cfg = AdaptiveSamplingCfg(flat_ground_only=False)
    mask = valid_starts(frames_left, lib.flat_ground, cfg)
    t0 = AdaptiveSampler(lib.num_frames, cfg, valid_start_mask=mask).sample(20000, gen)
    assert not lib.flat_ground[t0.numpy()].all()
    with pytest.raises(ValueError, match="flat_ground_only=false"):
        valid_starts(frames_left, np.zeros(lib.num_frames, bool), AdaptiveSamplingCfg())
    # With the boxes in the physics (terrain), every frame can start an episode by default ...
    on_boxes = valid_starts(frames_left, lib.flat_ground, AdaptiveSamplingCfg(), terrain=True)
    assert torch.equal(on_boxes, frames_left > 0)
    # ... unless asked for the old behaviour.
    flat = valid_starts(
        frames_left, lib.flat_ground, AdaptiveSamplingCfg(flat_ground_only=True), terrain=True
    )
    assert not bool(flat[torch.as_tensor(~lib.flat_ground)].any())


def _as_schema_1(src: Path, dst: Path) -> None:
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "r+") as h:
        for key in ("frames/flat_ground", "frames/source_keypoints", "clips/support"):
            del h[key]
        h.attrs["schema_version"] = 1
        del h.attrs["digest"]  # schema-1 libraries predate the clip-table digest


def test_schema_1_library_reads_as_all_flat_and_appends(library, step, tmp_path):
    old = tmp_path / "v1.h5"
    _as_schema_1(library, old)
    lib = MotionLibrary.open(old)
    assert (
        lib.schema_version == 1
        and lib.flat_ground.all()
        and lib.flat_ground.shape == (lib.num_frames,)
    )
    assert lib.source_keypoint_names == [] and all(c.support == [] for c in lib.clips)
    with LibraryWriter(old, append=True) as w:  # appending upgrades the file to schema 2
        w.add(replace(step[2], name="box_again"))
    lib = MotionLibrary.open(old)
    assert lib.schema_version == 2 and len(lib.clips) == 3
    assert lib.flat_ground[: lib.clip("box_again").start].all() and not lib.flat_ground.all()
    assert (
        lib.source_keypoints("box_again") is not None and lib.source_keypoints("box_step") is None
    )


def test_render_draws_stick_figure_and_boxes(library, tmp_path):
    import imageio.v3 as iio

    runner = CliRunner()
    out = {}
    for name, extra in (("plain", ["--no-skeleton"]), ("skeleton", [])):
        gif = tmp_path / f"{name}.gif"
        r = runner.invoke(
            app,
            [
                "inspect-motion",
                str(library),
                "--clip",
                "box_step",
                "--render",
                str(gif),
                "--start",
                "3.5",
                "--seconds",
                "0.3",
                *extra,
            ],
        )
        assert r.exit_code == 0, r.output
        out[name] = iio.imread(gif)
        assert out[name].shape[0] >= 3
    orange = lambda f: np.mean((f[..., 0] > 180) & (f[..., 1] < 140) & (f[..., 2] < 90))  # noqa: E731

    def brown(f):
        return np.mean(
            (np.abs(f[..., 0].astype(int) - 140) < 40)
            & (f[..., 2] < 110)
            & (f[..., 0] > f[..., 2] + 30)
        )

    assert orange(out["skeleton"]) > orange(out["plain"]) + 1e-3  # the stick figure is drawn
    assert brown(out["skeleton"]) > brown(out["plain"]) + 1e-3  # and the box under the robot
    r = runner.invoke(app, ["inspect-motion", str(library), "--json"])
    clip = next(c for c in json.loads(r.output)["clips"] if c["name"] == "box_step")
    assert len(clip["support_boxes"]) == 1 and 0 < clip["flat_ground_pct"] < 100


def test_a_heel_contact_with_the_toes_down_is_no_contact():
    """At a toe-off (the heel joint still held by the hysteresis) or a foot landing toes first,
    a heel-only contact of a foot pitched toes down is no contact: held on its heel, the toes
    would sink into the ground and the planted foot float above its spot."""
    heel = np.array([1, 1, 1, 1, 0], bool)
    toe = np.array([1, 0, 0, 0, 0], bool)
    down = np.array([0, 0, 1, 1, 1], bool)
    assert C.contact_state(heel, toe).tolist() == [C.FLAT, C.HEEL, C.HEEL, C.HEEL, C.NONE]
    assert C.contact_state(heel, toe, down).tolist() == [C.FLAT, C.HEEL, C.NONE, C.NONE, C.NONE]


def test_stair_boxes_do_not_overlap_and_a_foot_at_the_edge_keeps_its_ground():
    """Two steps whose padded footprints overlap: the higher is cut back to the lower's edge, so a
    foot standing at the lower step's front edge stays on the lower step's ground."""
    low = SupportBox(np.array([0.0, 0.0]), np.array([0.4, 0.3]), 0.2, 0.25, [(0, 10)])
    high = SupportBox(np.array([0.0, 0.25]), np.array([0.4, 0.6]), 0.4, 0.5, [(20, 30)])
    _trim_overlaps([low, high])
    assert high.lo[1] == pytest.approx(0.3) and low.hi[1] == pytest.approx(0.3)
    assert high.hi.tolist() == pytest.approx([0.4, 0.6]) and high.lo[0] == 0.0


def test_box_step_feet_do_not_float_and_stay_out_of_the_box(retargeter, step):
    """On the box the robot stays out of it. (The fixture's way down sinks the body straight
    through the box while it walks on: there a leg deeper than IKParams.support_box_release is
    left to follow its targets.)"""
    human, targets, traj = step
    assert traj.quality["foot_float_max_mm"] < 5.0
    scanner = GeometryScanner(LAFAN1_KEYPOINTS)
    p = FidelityParams()
    qpos = scanner.qpos(traj)
    depth = scanner.box_depth(qpos, traj, p.box_near_time, p.box_margin, p.box_human_inside)
    t = np.arange(traj.num_frames) / traj.fps
    assert depth[t < OFF].max() < 0.005, depth[t < OFF].max()
    # the check does measure there: the same robot 5 cm lower is about 5 cm inside the box
    on = (t > ON + RAMP) & (t < OFF)
    qpos[on, 2] -= 0.05
    sunk = scanner.box_depth(qpos, traj, p.box_near_time, p.box_margin, p.box_human_inside)
    assert np.median(sunk[on]) > 0.04, np.median(sunk[on])


def test_a_box_only_constrains_frames_near_its_contacts_and_clear_of_the_human(step):
    human, targets, _ = step
    sup = targets.support
    assert sup.near.shape == (human.num_frames, 1)
    t = np.arange(human.num_frames) / human.fps
    near_time = SupportParams().near_time
    assert not sup.near[t < ON - near_time - 0.1].any()
    assert sup.near[(t > ON + RAMP) & (t < OFF)].all()  # the human stands on it: not inside
    box = sup.boxes[0]
    inside = np.zeros((1, 1, 3))
    inside[0, 0, :2], inside[0, 0, 2] = 0.5 * (box.lo + box.hi), 0.5 * box.top
    assert not human_clear(sup.boxes, inside, sup.margin)[0, 0]


def _knee_into_box(limits: bool):
    """IK steps pulling the left knee forward 1 cm a frame, 20 cm on, into a box that starts
    11 cm in front of the knee joint: (deepest penetration of a left-leg geom into the box (m),
    pairs the box's near_pairs missed)."""
    robot = robot_geometry()
    ik = MinkIK(robot, ("pelvis",), IKParams())
    conf, lim = ik.configuration, ik.box_limit
    model = conf.model
    conf.update(robot.default_qpos)
    knee = conf.data.xpos[model.body("left_knee_link").id].copy()
    lo, hi = knee + [0.11, -0.1, -0.5], knee + [0.33, 0.1, 0.1]
    lim.place(lo[None], hi[None])
    task = mink.FrameTask("left_knee_link", "body", position_cost=1.0, orientation_cost=0.0)
    fixed = mink.FrameTask("pelvis", "body", position_cost=10.0, orientation_cost=10.0)
    fixed.set_target(conf.get_transform_frame_to_world("pelvis", "body"))
    leg = [g for g in range(model.ngeom) if "left" in model.body(model.geom_bodyid[g]).name]
    missed, deepest, fromto = 0, 0.0, np.empty(6)
    # measured on the URDF's meshes, where the IK's may be simplified
    truth = copy.deepcopy(urdf_collision_model(robot.cfg))
    place_boxes(truth, lim.pool, lo[None], hi[None])
    data = mujoco.MjData(truth)
    for i in range(40):
        task.set_target(mink.SE3.from_translation(knee + [min(0.01 * i, 0.2), 0.0, 0.0]))
        conf.update()
        data.qpos[:] = conf.q
        mujoco.mj_kinematics(truth, data)
        near = set(lim.near_pairs(data, lim.collision_detection_distance).tolist())
        for idx, (g1, g2) in enumerate(lim.geom_id_pairs):
            d = mujoco.mj_geomDistance(truth, data, g1, g2, 0.1, fromto)
            missed += d < lim.collision_detection_distance and idx not in near
            if g1 in leg or g2 in leg:
                deepest = max(deepest, -d)
        chosen = [ik.joint_limits, ik.velocity_limit] + ([lim] if limits else [])
        v = mink.solve_ik(conf, [task, fixed, ik.posture], 1 / 30, "daqp", 1e-3, limits=chosen)
        conf.integrate_inplace(v, 1 / 30)
    return deepest, missed


def test_the_ik_keeps_a_shin_out_of_a_box():
    free, _ = _knee_into_box(limits=False)
    boxed, missed = _knee_into_box(limits=True)
    assert free > 0.05, free  # the knee target pulls the leg deep into the box ...
    assert boxed < 0.002, boxed  # ... the box limit keeps every leg geom out of it
    assert missed == 0  # its near pairs hold every pair within the detection distance
