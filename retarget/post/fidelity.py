"""Fidelity of a retargeted clip to its source, by definitions that do not depend on the retargeter.

Everything here reads only the source motion (joint positions) and the robot trajectory as the
library stores it; contacts, floor level and scale are decided from the mocap and from the URDF,
never from the retargeter's own contact flags, ground estimate or fitted capsules. So the same
figures score any retargeter (ours, GMR, a hand-made one) and the library's per-clip report
agrees with an independent checker.

Evaluation rate: the robot trajectory is resampled to the library rate (50 Hz, as the library
stores it) and from there to the evaluation rate (30 fps); the source is brought to 30 fps by
linear interpolation. All figures are then computed frame by frame:

- keypoint error (mean, p95, mm): both hips, knees, ankles, shoulders, elbows, wrists. Per frame
  each set is translated so the midpoint of its two hips is the origin and rotated by its own
  heading (the horizontal direction perpendicular to the right-to-left hip vector); the human set
  is scaled by one least-squares factor per clip, s = sum(h . r) / sum(h . h).
- self-collision (% of frames): MuJoCo's collision of the URDF's own collision geometry (meshes
  as convex hulls, spheres, cylinders; no fitted capsules), every pair of bodies except a body
  and its nearest ancestor that has collision geometry; bodies on fixed joints count as part of
  their parent. A frame counts when some pair is more than `self_depth` deep.
- floor penetration (max, mm): deepest penetration of any robot collision geom into z = 0.
- planted-foot slide (cm/s): frames where the human ankle and toe of a side both move slower
  than `slow_speed` horizontally and the robot foot's lowest collision point is within
  `plant_height` of the floor: mean horizontal speed of the centre of the foot's collision geoms.
- swing drag (%): mid-swing frames are those where the human ankle and toe both move faster than
  `slow_speed` while some human joint is within `swing_floor` of the floor level (the lowest of
  the foot joints' planted heights). The human clearance is the smaller rise of the two joints
  above their own planted height (`planted_percentile` of their heights while slow), times the
  keypoint scale; a frame drags when the robot foot's lowest point is more than `drag_tol` below.
- jerk (rad/s^3): mean |third difference| of the joint angles * fps^3.
- joint speed: frames (%) where some joint's speed (forward difference) exceeds
  `speed_fraction` x its limit, the longest such run (frames) and the largest speed / limit.
- support-box penetration (max, mm; frames % deeper than `self_depth`): deepest penetration of
  any robot collision geom into a support box the clip stores (boxes the human stood on, which
  are not in the mocap: the footprint less `box_margin`, x [0, top]), on the frames within
  `box_near_time` of a foot standing on it where no joint of the stored scaled source skeleton
  is more than `box_human_inside` inside it.
- per segment: keypoint error on upright and on low frames, low meaning the human hip midpoint
  is less than `low_fraction` x the rest leg length (hip to ankle) above the floor level; and
  on each, the whole-body orientation (mean, p95, deg): the world angle between the human's and
  the robot's trunk direction (hip midpoint to shoulder midpoint), pelvis axis (right to left
  hip) and shoulder axis (right to left shoulder), from the keypoints only (torso tilted
  sideways, pelvis rolled or turned away from the human's).
- keypoint lag (s, and where it starts, s): the longest stretch of frames whose keypoint error
  (mean over the keypoints) stays above `lag_factor` x the clip's median of it
  (`motionlib.windows.longest_stretch`): how long the robot stays off the human before it
  rejoins.
- worst windows: the `windows` worst non-overlapping windows of `window_s` seconds
  (`motionlib.windows`, stored there as flat keys) of three per-frame figures: keypoint error
  (mm, mean over the keypoints), planted-foot slide (cm/s, the faster planted foot, 0 when
  none is) and penetration (mm, the deeper of floor and support boxes).

All the definitions are in this one module, so that a checker reads them in one place; hence
its length (about 570 lines).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass

import mujoco
import numpy as np

from ...motionlib.robot import (
    RobotConfig,
    box_pool,
    load_robot_config,
    place_boxes,
    robot_geoms,
    urdf_collision_model,
)
from ...motionlib.trajectory import RobotTrajectory, resample
from ...motionlib.windows import longest_run, longest_stretch, window_keys, worst_windows
from ..io import HumanMotion
from ..mapping.support import SupportBox, box_near, human_clear
from .collisions import deepest_contacts


@dataclass(frozen=True)
class FidelityParams:
    """Thresholds of the definitions in the module docstring (human metres unless said)."""

    fps: float = 30.0  # evaluation rate (Hz)
    library_fps: float = 50.0  # the robot trajectory goes through this rate first, as stored
    self_depth: float = 0.005  # m, deeper self-penetration counts
    slow_speed: float = 0.25  # m/s, horizontal speed of a planted / swinging joint
    plant_height: float = 0.02  # m (robot), foot lowest point this close to the floor: planted
    swing_floor: float = 0.15  # m, some joint this close to the floor level: not flight/obstacle
    drag_tol: float = 0.01  # m (robot), foot lower than the scaled human clearance by more: drags
    planted_percentile: float = 5.0  # of a joint's heights while slow: its planted height
    speed_fraction: float = 0.9  # of the joint velocity limit
    low_fraction: float = 0.75  # hip height / rest leg length below which a frame is "low"
    box_near_time: float = 1.0  # s: a support box counts this close to a foot standing on it
    box_human_inside: float = 0.03  # m: ... unless a source joint is this deep inside it
    box_margin: float = 0.05  # m the stored footprints are padded by around the feet that stood
    # there (the retargeter's default); the solid box is the footprint less this margin
    # keypoint lag: the longest stretch of frames whose keypoint error is above this multiple of
    # the clip's median (the robot held back by a speed budget or a constraint, not rejoining)
    lag_factor: float = 2.0
    window_s: float = 5.0  # s, length of a worst window
    windows: int = 3  # worst windows per figure


@dataclass(frozen=True)
class Keypoints:
    """Matching human joints and robot bodies; the first two are the left and right hips.

    feet: side -> (human ankle joint, human toe joint, robot foot body).
    """

    human: tuple[str, ...]
    robot: tuple[str, ...]
    feet: dict


_ROBOT_KEYPOINTS = (
    "left_hip_roll_link",
    "right_hip_roll_link",
    "left_knee_link",
    "left_ankle_roll_link",
    "left_shoulder_roll_link",
    "left_elbow_link",
    "left_wrist_yaw_link",
    "right_knee_link",
    "right_ankle_roll_link",
    "right_shoulder_roll_link",
    "right_elbow_link",
    "right_wrist_yaw_link",
)
LAFAN1_KEYPOINTS = Keypoints(
    human=(
        "LeftUpLeg",
        "RightUpLeg",
        "LeftLeg",
        "LeftFoot",
        "LeftArm",
        "LeftForeArm",
        "LeftHand",
        "RightLeg",
        "RightFoot",
        "RightArm",
        "RightForeArm",
        "RightHand",
    ),
    robot=_ROBOT_KEYPOINTS,
    feet={
        "left": ("LeftFoot", "LeftToe", "left_ankle_roll_link"),
        "right": ("RightFoot", "RightToe", "right_ankle_roll_link"),
    },
)
SMPL_KEYPOINTS = Keypoints(
    human=(
        "L_Hip",
        "R_Hip",
        "L_Knee",
        "L_Ankle",
        "L_Shoulder",
        "L_Elbow",
        "L_Wrist",
        "R_Knee",
        "R_Ankle",
        "R_Shoulder",
        "R_Elbow",
        "R_Wrist",
    ),
    robot=_ROBOT_KEYPOINTS,
    feet={
        "left": ("L_Ankle", "L_Foot", "left_ankle_roll_link"),
        "right": ("R_Ankle", "R_Foot", "right_ankle_roll_link"),
    },
)


def keypoints_for(source_format: str) -> Keypoints:
    return SMPL_KEYPOINTS if source_format.startswith("amass") else LAFAN1_KEYPOINTS


# ---------------------------------------------------------------------------------------------
# The URDF's own collision geometry (motionlib.robot.urdf_collision_model)


@dataclass
class GeometryScan:
    """Per frame: self_depth (T,) m deepest self-penetration (0: none), self_pair (T, 2) body ids
    of that pair (-1: none), floor_depth (T,) m, body_pos (T, K, 3) m of the keypoint bodies,
    foot_low / foot_centre: side -> (T,) m lowest collision point height and (T, 3) m centre of
    the foot's collision geoms."""

    self_depth: np.ndarray
    self_pair: np.ndarray
    floor_depth: np.ndarray
    body_pos: np.ndarray
    foot_low: dict
    foot_centre: dict


class GeometryScanner:
    """Runs MuJoCo's collision on the mesh model frame by frame."""

    def __init__(self, keypoints: Keypoints, cfg: RobotConfig | None = None):
        self.cfg = cfg or load_robot_config()
        self.model = urdf_collision_model(self.cfg)
        self.data = mujoco.MjData(self.model)
        self._box_model: mujoco.MjModel | None = None  # a copy whose pool boxes are placed
        m = self.model
        self.floor = next(
            g for g in range(m.ngeom) if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE
        )
        self.joint_qpos = np.array([m.joint(n).qposadr[0] for n in self.cfg.joint_names])
        self.keypoint_ids = np.array([m.body(b).id for b in keypoints.robot])
        self.feet = {}
        for side, (_, _, body) in keypoints.feet.items():
            bid = m.body(body).id
            geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] == bid and m.geom_conaffinity[g]]
            if any(m.geom_type[g] != mujoco.mjtGeom.mjGEOM_SPHERE for g in geoms) or not geoms:
                raise ValueError(f"foot body {body}: expected sphere collision geoms only")
            self.feet[side] = (np.array(geoms), m.geom_size[geoms, 0].copy())

    def box_depth(
        self,
        qpos: np.ndarray,
        traj: RobotTrajectory,
        near_time: float,
        margin: float,
        human_inside: float,
    ) -> np.ndarray:
        """(T,) m deepest penetration of a robot collision geom into the support boxes of traj
        (at qpos (T, nq)) on the frames each box counts (module docstring); 0 without boxes."""
        T = len(qpos)
        depth = np.zeros(T)
        if not traj.support_boxes:
            return depth
        if self._box_model is None:
            self._box_model = copy.deepcopy(self.model)
            self._box_data = mujoco.MjData(self._box_model)
        m, d = self._box_model, self._box_data
        pool = box_pool(m)[:1]  # one pool box, moved from box to box
        geoms = np.array(robot_geoms(m))
        boxes = [
            SupportBox(np.array(b["lo"]), np.array(b["hi"]), b["top"], b["top"], b["segments"])
            for b in traj.support_boxes
        ]
        near = box_near(boxes, T, near_time * traj.fps)
        if traj.source_keypoints is not None:
            near &= human_clear(boxes, traj.source_keypoints[:T], margin, human_inside)
        # 1 m below the floor: a geom is measured to the box's top or sides, the faces it could
        # have come through, never to a bottom face at floor level
        solid = [box.solid(margin, depth=1.0) for box in boxes]
        fromto = np.empty(6)
        for t in np.flatnonzero(near.any(axis=1)):
            d.qpos[:] = qpos[t]
            mujoco.mj_kinematics(m, d)
            for b in np.flatnonzero(near[t]):
                lo, hi = solid[b]
                place_boxes(m, pool, lo[None], hi[None])
                centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
                d.geom_xpos[pool[0]] = centre  # what mj_kinematics would put there
                gap = np.abs(d.geom_xpos[geoms] - centre) - half
                reach = np.linalg.norm(np.maximum(gap, 0.0), axis=1) - m.geom_rbound[geoms]
                for g in geoms[reach <= 0.0]:
                    dist = mujoco.mj_geomDistance(m, d, int(pool[0]), int(g), 0.0, fromto)
                    depth[t] = max(depth[t], -dist)
        return depth

    def qpos(self, traj: RobotTrajectory) -> np.ndarray:
        q = np.tile(self.model.qpos0, (traj.num_frames, 1))
        q[:, :3], q[:, 3:7], q[:, self.joint_qpos] = traj.root_pos, traj.root_quat, traj.joint_pos
        return q

    def __call__(self, qpos: np.ndarray) -> GeometryScan:
        m, d = self.model, self.data
        T = len(qpos)
        self_depth, floor_depth = np.zeros(T), np.zeros(T)
        self_pair = np.full((T, 2), -1)
        body_pos = np.empty((T, len(self.keypoint_ids), 3))
        low = {s: np.empty(T) for s in self.feet}
        centre = {s: np.empty((T, 3)) for s in self.feet}
        for t in range(T):
            d.qpos[:] = qpos[t]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            body_pos[t] = d.xpos[self.keypoint_ids]
            for s, (geoms, radius) in self.feet.items():
                xyz = d.geom_xpos[geoms]
                low[s][t] = float(np.min(xyz[:, 2] - radius))
                centre[s][t] = xyz.mean(axis=0)
            floor_depth[t], self_depth[t], i = deepest_contacts(d, self.floor)
            if i >= 0:
                self_pair[t] = m.geom_bodyid[d.contact.geom[i]]
        return GeometryScan(self_depth, self_pair, floor_depth, body_pos, low, centre)


# ---------------------------------------------------------------------------------------------
# Maths on arrays (tested on their own)


def horizontal_speed(track: np.ndarray, fps: float) -> np.ndarray:
    """(T,) m/s horizontal speed of a point track (T, 3), central differences."""
    if len(track) < 2:
        return np.zeros(len(track))
    return np.linalg.norm(np.gradient(track[:, :2], axis=0), axis=-1) * fps


def heading_frame(points: np.ndarray, left: int = 0, right: int = 1) -> np.ndarray:
    """points (T, K, 3) translated to the midpoint of points[:, left] and points[:, right] and
    rotated about z so the heading (perpendicular to right -> left, horizontal) is +x."""
    mid = 0.5 * (points[:, left] + points[:, right])
    lateral = points[:, left, :2] - points[:, right, :2]
    yaw = np.arctan2(-lateral[:, 0], lateral[:, 1])  # forward = (ly, -lx)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    p = points - mid[:, None]
    out = p.copy()
    out[..., 0] = c * p[..., 0] + s * p[..., 1]
    out[..., 1] = -s * p[..., 0] + c * p[..., 1]
    return out


def keypoint_errors(human: np.ndarray, robot: np.ndarray) -> tuple[np.ndarray, float]:
    """Distances (T, K) m between hip-rooted, heading-aligned keypoints human (T, K, 3) (scaled by
    the least-squares factor) and robot (T, K, 3), and that factor."""
    h, r = heading_frame(human), heading_frame(robot)
    scale = float(np.sum(h * r) / max(np.sum(h * h), 1e-12))
    return np.linalg.norm(scale * h - r, axis=-1), scale


def direction_errors(human: np.ndarray, robot: np.ndarray, shoulders: tuple[int, int]) -> dict:
    """Per frame (T,) rad, the angle between the human's and the robot's world directions of the
    trunk (hip midpoint to shoulder midpoint: its tilt), the pelvis (right to left hip) and the
    shoulders (right to left shoulder), from keypoints (T, K, 3) whose first two are the left and
    right hips; `shoulders` the indices of the left and right shoulder."""
    left, right = shoulders

    def axes(p: np.ndarray) -> dict:
        hips, arms = 0.5 * (p[:, 0] + p[:, 1]), 0.5 * (p[:, left] + p[:, right])
        return {
            "trunk_up": arms - hips,
            "pelvis_axis": p[:, 0] - p[:, 1],
            "shoulder_axis": p[:, left] - p[:, right],
        }

    h_axes, r_axes = axes(human), axes(robot)
    out = {}
    for name, h in h_axes.items():
        r = r_axes[name]
        norms = np.linalg.norm(h, axis=-1) * np.linalg.norm(r, axis=-1)
        cos = np.sum(h * r, axis=-1) / np.maximum(norms, 1e-12)
        out[name] = np.arccos(np.clip(cos, -1.0, 1.0))
    return out


def planted_height(z: np.ndarray, slow: np.ndarray, percentile: float) -> float:
    """Height (m) of a joint when planted: the percentile of its heights z (T,) while slow (T,)."""
    return float(np.percentile(z[slow] if slow.any() else z, percentile))


def jerk_mean(joint_pos: np.ndarray, fps: float) -> float:
    """Mean |third difference| * fps^3 (rad/s^3) of joints (T, J)."""
    return (
        float(np.abs(np.diff(joint_pos, n=3, axis=0)).mean() * fps**3)
        if len(joint_pos) > 3
        else 0.0
    )


def speed_figures(joint_pos: np.ndarray, fps: float, limit: np.ndarray, fraction: float) -> dict:
    """Frames (%) above fraction x limit (J,), the longest such run and the max speed / limit."""
    if len(joint_pos) < 2:
        return {
            "joint_speed_over_pct": 0.0,
            "joint_speed_over_run": 0.0,
            "joint_speed_ratio_max": 0.0,
        }
    ratio = np.abs(np.diff(joint_pos, axis=0)) * fps / limit
    over = (ratio > fraction).any(axis=1)
    return {
        "joint_speed_over_pct": 100 * float(over.mean()),
        "joint_speed_over_run": float(longest_run(over)[1]),
        "joint_speed_ratio_max": float(ratio.max()),
    }


def foot_figures(
    ankle: np.ndarray,
    toe: np.ndarray,
    low: np.ndarray,
    centre: np.ndarray,
    fps: float,
    floor: float,
    any_low: np.ndarray,
    scale: float,
    p: FidelityParams,
) -> tuple:
    """One foot: planted-frame slide speeds (n,) m/s, swing-frame drag flags (m,) bool and the
    planted frames (T,) bool (the n).

    ankle, toe (T, 3) m human tracks; low (T,) m robot foot lowest point; centre (T, 3) m its
    geometry centre; floor: human floor level (m); any_low (T,) bool: some human joint near it.
    """
    slow_a = horizontal_speed(ankle, fps) < p.slow_speed
    slow_t = horizontal_speed(toe, fps) < p.slow_speed
    planted = slow_a & slow_t & (low < p.plant_height)
    slide = horizontal_speed(centre, fps)[planted]
    fast = (~slow_a) & (~slow_t) & any_low
    rise = np.minimum(
        ankle[:, 2] - planted_height(ankle[:, 2], slow_a, p.planted_percentile),
        toe[:, 2] - planted_height(toe[:, 2], slow_t, p.planted_percentile),
    )
    drag = low[fast] < scale * rise[fast] - p.drag_tol
    return slide, drag, planted


def resample_points(x: np.ndarray, fps: float, new_fps: float) -> np.ndarray:
    """x (T, ...) at fps linearly resampled to new_fps on the grid j / new_fps (as the library)."""
    if abs(fps - new_fps) < 1e-9:
        return x
    n = int(np.floor((len(x) - 1) / fps * new_fps + 1e-9)) + 1
    s = np.arange(n) / new_fps * fps
    i0 = np.minimum(np.floor(s).astype(int), len(x) - 1)
    i1 = np.minimum(i0 + 1, len(x) - 1)
    a = (s - i0).reshape(-1, *([1] * (x.ndim - 1)))
    return x[i0] + (x[i1] - x[i0]) * a


# ---------------------------------------------------------------------------------------------
# The report


def fidelity_report(
    human: HumanMotion,
    traj: RobotTrajectory,
    scanner: GeometryScanner,
    keypoints: Keypoints | None = None,
    params: FidelityParams = FidelityParams(),
) -> dict:
    """All figures of the module docstring for one clip, as a flat dict of floats."""
    p = params
    kp = keypoints or keypoints_for(human.source_format)
    robot = resample(resample(traj, p.library_fps), p.fps)
    src = resample_points(human.joint_pos_w, human.fps, p.fps)
    T = min(len(src), robot.num_frames)
    src = src[:T]
    robot = dataclasses.replace(
        robot,
        root_pos=robot.root_pos[:T],
        root_quat=robot.root_quat[:T],
        joint_pos=robot.joint_pos[:T],
    )
    scan = scanner(scanner.qpos(robot))
    idx = [human.index(j) for j in kp.human]
    err, scale = keypoint_errors(src[:, idx], scan.body_pos)

    # Human floor level and low frames, from the mocap alone.
    planted = {}
    for ankle, toe, _ in kp.feet.values():
        for j in (ankle, toe):
            z = src[:, human.index(j), 2]
            planted[j] = planted_height(
                z,
                horizontal_speed(src[:, human.index(j)], p.fps) < p.slow_speed,
                p.planted_percentile,
            )
    floor = min(planted.values())
    any_low = (src[..., 2] - floor).min(axis=1) < p.swing_floor
    hip_mid = 0.5 * (src[:, idx[0], 2] + src[:, idx[1], 2]) - floor
    leg = _rest_leg_length(human, kp)
    low_frames = hip_mid < p.low_fraction * leg

    slides, drags = [], []
    slide_frames = np.zeros(T)  # m/s, the faster planted foot
    for side, (ankle, toe, _) in kp.feet.items():
        s, dr, on = foot_figures(
            src[:, human.index(ankle)],
            src[:, human.index(toe)],
            scan.foot_low[side],
            scan.foot_centre[side],
            p.fps,
            floor,
            any_low,
            scale,
            p,
        )
        slides.append(s)
        drags.append(dr)
        slide_frames[on] = np.maximum(slide_frames[on], s)
    slide, drag = np.concatenate(slides), np.concatenate(drags)

    def seg(mask: np.ndarray, key: str) -> dict:
        e = err[mask]
        out = {
            f"keypoint_err_{key}_mean_mm": 1e3 * float(e.mean()) if e.size else 0.0,
            f"keypoint_err_{key}_p95_mm": 1e3 * float(np.percentile(e, 95)) if e.size else 0.0,
        }
        for name, a in angles.items():
            a = np.degrees(a[mask])
            out[f"{name}_err_{key}_mean_deg"] = float(a.mean()) if a.size else 0.0
            out[f"{name}_err_{key}_p95_deg"] = float(np.percentile(a, 95)) if a.size else 0.0
        return out

    shoulders = (
        kp.robot.index("left_shoulder_roll_link"),
        kp.robot.index("right_shoulder_roll_link"),
    )
    angles = direction_errors(src[:, idx], scan.body_pos, shoulders)

    over = scan.self_depth > p.self_depth
    box = scanner.box_depth(
        scanner.qpos(robot), robot, p.box_near_time, p.box_margin, p.box_human_inside
    )
    report = {
        "eval_frames": float(T),
        "keypoint_err_mean_mm": 1e3 * float(err.mean()),
        "keypoint_err_p95_mm": 1e3 * float(np.percentile(err, 95)),
        "keypoint_scale": scale,
        **seg(~low_frames, "upright"),
        **seg(low_frames, "low"),
        "low_pct": 100 * float(low_frames.mean()),
        "self_collision_pct": 100 * float(over.mean()),
        "self_collision_max_mm": 1e3 * float(scan.self_depth.max()),
        "floor_penetration_max_mm": 1e3 * float(scan.floor_depth.max()),
        "box_penetration_max_mm": 1e3 * float(box.max()),
        "box_penetration_pct": 100 * float(np.mean(box > p.self_depth)),
        "foot_slide_mean_cm_s": 100 * float(slide.mean()) if slide.size else 0.0,
        "swing_drag_pct": 100 * float(drag.mean()) if drag.size else 0.0,
        "jerk_mean": jerk_mean(robot.joint_pos, p.fps),
        **speed_figures(robot.joint_pos, p.fps, scanner.cfg.velocity_limit, p.speed_fraction),
    }
    per_frame = {
        "keypoint_err_mm": 1e3 * err.mean(axis=1),
        "foot_slide_cm_s": 100 * slide_frames,
        "penetration_mm": 1e3 * np.maximum(np.maximum(scan.floor_depth, box), 0.0),
    }
    lag_start, lag = longest_stretch(per_frame["keypoint_err_mm"], p.lag_factor)
    report.update(keypoint_lag_s=lag / p.fps, keypoint_lag_start_s=lag_start / p.fps)
    n = int(round(p.window_s * p.fps))
    for figure, x in per_frame.items():
        windows = worst_windows(x, n, p.windows)
        report.update(window_keys(figure, [(a / p.fps, b / p.fps, v) for a, b, v in windows]))
    return report


def worst_self_pairs(
    scan: GeometryScan, model: mujoco.MjModel, depth: float, top: int = 3
) -> list[tuple]:
    """(body a, body b, frames) of the pairs most often deeper than `depth`, most frequent first."""
    sel = scan.self_depth > depth
    pairs, counts = np.unique(np.sort(scan.self_pair[sel], axis=1), axis=0, return_counts=True)
    order = np.argsort(-counts)[:top]
    return [
        (model.body(int(pairs[i, 0])).name, model.body(int(pairs[i, 1])).name, int(counts[i]))
        for i in order
    ]


def _rest_leg_length(human: HumanMotion, kp: Keypoints) -> float:
    """m, hip to ankle along the rest skeleton, mean of both sides."""
    lengths = np.linalg.norm(human.rest_offsets, axis=1)
    out = []
    for hip, (ankle, _, _) in zip(kp.human[:2], kp.feet.values()):
        total, j = 0.0, human.index(ankle)
        while j != human.index(hip) and j >= 0:
            total += lengths[j]
            j = int(human.parents[j])
        out.append(total)
    return float(np.mean(out))
