"""Per-clip quality report of a retargeted motion: how the retargeter itself did.

The figures a user compares retargeters by (keypoint error, self-collision, floor penetration,
planted-foot slide, swing drag, jerk, joint speed, upright/low segments) come from
`fidelity.py`'s independent definitions and are added by the pipeline. This module reports what
only the retargeter knows, on the final trajectory at the source rate:

- target_err_mean_mm / target_err_p95_mm: distance between each position-tracked body's
  matched point and its IK target (the scaled human keypoint);
- joint_limit_violations: (frame, joint) entries outside the joint range (count);
- held_slide_mean_cm_s / held_slide_p95_cm_s: horizontal speed of the held sole point (front
  spheres while the toe is down, back spheres on the heel only) over consecutive frames holding
  the same point, on the retargeter's own contacts;
- foot_float_mean_mm / foot_float_max_mm: height of the lowest of the held spheres' bottoms
  above the ground under the foot (the floor, or a support box's top) during contact;
- joint_speed_max_rad_s: largest |frame-to-frame joint step| * fps;
- contact_pct, floor_lift_max_mm, ground_m, scale_<chain>, twist_flips: how the clip was handled;
- support_boxes, support_height_max_m (robot world), not_flat_pct, not_flat_segments: the support
  above the floor (`mapping/support.py`); the boxes themselves (height, footprint, the frames a
  foot stood on each) go to the library's clips/support and to `retarget --report`.
"""

from __future__ import annotations

import numpy as np

from ...motionlib import quat as Q
from ...motionlib.robot import BatchedFK, RobotGeometry
from ..mapping import ANCHOR, NONE, IKTargets


def quality_report(
    qpos: np.ndarray,
    targets: IKTargets,
    robot: RobotGeometry,
    fps: float,
    lift: np.ndarray,
    fk: BatchedFK | None = None,
) -> dict[str, float]:
    """The report for qpos (T, nq) at fps; ``fk`` a BatchedFK of robot.model to reuse (building one
    costs ~0.1 s, more than the report itself)."""
    model = robot.model
    T = len(qpos)
    # all frames at once; BatchedFK's body index is MuJoCo's body id - 1 (no world body)
    fk = fk or BatchedFK(model, robot.cfg)
    pos, quat = fk(qpos[:, :3], qpos[:, 3:7], qpos[:, robot.joint_qpos])
    body_ids = [model.body(b).id - 1 for b in targets.bodies]
    feet = {foot: model.body(robot.soles[foot].body).id - 1 for foot in robot.soles}
    tracked = targets.position_weight[0] > 0
    body_pos, body_quat = pos[:, body_ids], quat[:, body_ids]
    foot_pos = {f: pos[:, b] for f, b in feet.items()}
    foot_quat = {f: quat[:, b] for f, b in feet.items()}
    points = body_pos + Q.rotate(body_quat, np.broadcast_to(targets.local_points, body_pos.shape))
    err = np.linalg.norm(points - targets.keypoints, axis=-1)[:, tracked]

    q = qpos[:, robot.joint_qpos]
    lo, hi = robot.joint_range[:, 0], robot.joint_range[:, 1]
    violations = int(np.sum((q < lo - 1e-6) | (q > hi + 1e-6)))
    speed = np.abs(np.diff(q, axis=0)) * fps if T > 1 else np.zeros((1, q.shape[1]))

    slides, floats = [], []
    for foot in feet:
        state = targets.anchor_state[foot]
        sole = robot.soles[foot]
        anchor = np.zeros((T, 3))
        low = np.zeros(T)  # m, lowest centre of the held spheres: a foot rolled on its heel
        # rests on one back sphere, the other (and their mean, the anchor) above the ground
        for s, name in ANCHOR.items():
            sel = state == s
            fq = foot_quat[foot][sel]
            anchor[sel] = foot_pos[foot][sel] + Q.rotate(
                fq, np.broadcast_to(sole.anchors[name], (sel.sum(), 3))
            )
            spheres = sole.anchor_spheres[name]
            low[sel] = foot_pos[foot][sel, 2] + np.min(
                [Q.rotate(fq, np.broadcast_to(c, (sel.sum(), 3)))[:, 2] for c in spheres], axis=0
            )
        held = np.array([ANCHOR.get(int(s), "") for s in state])
        same = (held[1:] == held[:-1]) & (state[1:] != NONE)
        slides.append(np.linalg.norm(np.diff(anchor[:, :2], axis=0), axis=-1)[same] * fps)
        floats.append((low - targets.ground_height(foot))[state != NONE] - sole.radius)
    slide = np.concatenate(slides)
    float_ = np.maximum(np.concatenate(floats), 0.0)
    contact = np.logical_or(*targets.contact.values())

    report = {
        "frames": float(T),
        "target_err_mean_mm": 1e3 * float(err.mean()),
        "target_err_p95_mm": 1e3 * float(np.percentile(err, 95)),
        "joint_limit_violations": float(violations),
        "held_slide_mean_cm_s": 100 * float(slide.mean()) if slide.size else 0.0,
        "held_slide_p95_cm_s": 100 * float(np.percentile(slide, 95)) if slide.size else 0.0,
        "foot_float_mean_mm": 1e3 * float(float_.mean()) if float_.size else 0.0,
        "foot_float_max_mm": 1e3 * float(float_.max()) if float_.size else 0.0,
        "joint_speed_max_rad_s": float(speed.max()),
        "contact_pct": 100 * float(contact.mean()),
        "floor_lift_max_mm": 1e3 * float(lift.max()),
        "ground_m": targets.ground,
        "twist_flips": float(len(targets.flipped)),
    }
    report.update({f"scale_{k}": v for k, v in targets.scales.items()})
    if targets.support is not None:
        sup = targets.support
        report.update(
            support_boxes=float(len(sup.boxes)),
            support_height_max_m=max((b.top for b in sup.boxes), default=0.0),
            not_flat_pct=100 * float(np.mean(~sup.flat_ground)),
            not_flat_segments=float(len(sup.segments())),
        )
    return report
