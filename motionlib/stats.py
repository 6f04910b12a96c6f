"""Per-clip statistics of a motion library (for `inspect-motion`)."""

from __future__ import annotations

import numpy as np

from .library.reader import MotionLibrary
from .library.schema import ClipInfo
from .robot import build_mj_model, joint_qpos_indices


def joint_limits() -> np.ndarray:
    """(J, 2) lower/upper position limits (rad) in the robot's joint order, from the model."""
    model = build_mj_model()
    jids = [model.jnt_qposadr.tolist().index(a) for a in joint_qpos_indices(model)]
    return model.jnt_range[jids]


def clip_summary(lib: MotionLibrary, clip: ClipInfo) -> dict:
    """Length, duration, root travel (m, horizontal path length), max joint speed (rad/s) and the
    smallest joint-limit margin (rad; negative means a violation), plus the stored quality metrics."""
    f = lib.clip_fields(clip.name)
    to_np = lambda x: x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)  # noqa: E731
    root = to_np(f["root_pos"])
    qj = to_np(f["joint_pos"])
    vj = np.abs(to_np(f["joint_vel"]))
    lim = joint_limits()
    margin = np.minimum(qj - lim[:, 0], lim[:, 1] - qj)  # (T, J)
    jmax = int(np.argmax(vj.max(axis=0)))
    jmin = int(np.argmin(margin.min(axis=0)))
    return {
        "name": clip.name,
        "source_file": clip.source_file,
        "source_format": clip.source_format,
        "source_fps": clip.source_fps,
        "start": clip.start,
        "frames": clip.length,
        "duration_s": clip.length / lib.fps,
        "root_travel_m": float(np.linalg.norm(np.diff(root[:, :2], axis=0), axis=1).sum()),
        "max_joint_speed": float(vj.max()),
        "max_joint_speed_joint": lib.joint_names[jmax],
        "min_limit_margin": float(margin.min()),
        "min_limit_margin_joint": lib.joint_names[jmin],
        "quality": clip.quality,
    }
