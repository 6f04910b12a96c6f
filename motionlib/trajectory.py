"""Robot trajectories and the per-frame quantities the library stores.

A :class:`RobotTrajectory` is what a retargeter or an importer produces: the root pose and the
joint positions of one clip at its own rate. :func:`library_frames` resamples it to the library
rate and derives everything else (joint velocities, body poses and velocities) in batch.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import quat as Q
from .robot import BatchedFK

FRAME_FIELDS = (
    "root_pos",  # (N, 3) m, world
    "root_quat",  # (N, 4) wxyz, world
    "joint_pos",  # (N, J) rad
    "joint_vel",  # (N, J) rad/s
    "body_pos_w",  # (N, B, 3) m, world
    "body_quat_w",  # (N, B, 4) wxyz, world
    "body_lin_vel_w",  # (N, B, 3) m/s, world
    "body_ang_vel_w",  # (N, B, 3) rad/s, world
)


@dataclass
class RobotTrajectory:
    """One clip of robot motion at its own rate.

    root_pos (T, 3) m world, root_quat (T, 4) wxyz world, joint_pos (T, J) rad in the robot's
    joint order, fps in Hz. `quality` holds per-clip metrics (floats) that the library stores.

    Optional, from a retargeter (library schema 2): flat_ground (T,) bool, False where the
    source stands on something above the floor (support_boxes: JSON-able dicts lo, hi (2,) m,
    top m, segments); source_keypoints (T, S, 3) m world, the scaled source skeleton, named by
    source_keypoint_names (S,).
    """

    name: str
    fps: float
    root_pos: np.ndarray
    root_quat: np.ndarray
    joint_pos: np.ndarray
    source_file: str = ""
    source_format: str = ""
    source_range_s: tuple[float, float] | None = None
    """(first, last) frame times (s) within the source file; None: not known (imported motion)."""
    source_fps: float | None = None
    """Hz of the source file, where it differs from fps (a resampled clip); None: fps."""
    quality: dict = field(default_factory=dict)
    flat_ground: np.ndarray | None = None
    support_boxes: list = field(default_factory=list)
    source_keypoints: np.ndarray | None = None
    source_keypoint_names: tuple = ()

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    def validate(self, num_joints: int) -> None:
        """Raise ValueError naming the clip and frame for bad shapes, NaN/Inf or an empty clip."""
        T = self.num_frames
        if T == 0:
            raise ValueError(f"clip {self.name!r}: no frames")
        if not np.isfinite(self.fps) or self.fps <= 0:
            raise ValueError(f"clip {self.name!r}: frame rate {self.fps} is not a positive number")
        expect = {"root_pos": (T, 3), "root_quat": (T, 4), "joint_pos": (T, num_joints)}
        for key, shape in expect.items():
            arr = getattr(self, key)
            if arr.shape != shape:
                raise ValueError(
                    f"clip {self.name!r}: {key} has shape {arr.shape}, expected {shape}"
                )
            bad = ~np.isfinite(arr).all(axis=tuple(range(1, arr.ndim)))
            if bad.any():
                raise ValueError(
                    f"clip {self.name!r}, frame {int(np.argmax(bad))}: {key} is NaN or Inf"
                )
        norms = np.linalg.norm(self.root_quat, axis=1)
        if (norms < 1e-6).any():
            raise ValueError(
                f"clip {self.name!r}, frame {int(np.argmax(norms < 1e-6))}: root_quat is zero"
            )


def resample(traj: RobotTrajectory, fps: float) -> RobotTrajectory:
    """Resample to `fps`: linear interpolation of positions and joints, slerp of the root rotation.

    The clip keeps its duration (T - 1) / fps_src; output frames are at j / fps for
    j = 0 .. floor(duration * fps).
    """
    if abs(traj.fps - fps) < 1e-9:
        return traj
    duration = (traj.num_frames - 1) / traj.fps
    n = int(np.floor(duration * fps + 1e-9)) + 1
    s = np.arange(n) / fps * traj.fps  # fractional source frame of every output frame
    i0 = np.minimum(np.floor(s).astype(int), traj.num_frames - 1)
    i1 = np.minimum(i0 + 1, traj.num_frames - 1)
    a = s - i0
    lerp = lambda x: x[i0] + (x[i1] - x[i0]) * a[:, None]  # noqa: E731
    root_quat = Q.normalize(traj.root_quat)
    return RobotTrajectory(
        name=traj.name,
        fps=fps,
        root_pos=lerp(traj.root_pos),
        root_quat=Q.slerp(root_quat[i0], root_quat[i1], a),
        joint_pos=lerp(traj.joint_pos),
        source_file=traj.source_file,
        source_format=traj.source_format,
        source_range_s=traj.source_range_s,
        source_fps=traj.source_fps or traj.fps,
        quality=dict(traj.quality),
        # a library frame is flat only if both source frames around it are
        flat_ground=None
        if traj.flat_ground is None
        else traj.flat_ground[i0] & traj.flat_ground[i1],
        support_boxes=[resample_box(b, traj.fps, fps) for b in traj.support_boxes],
        source_keypoints=None
        if traj.source_keypoints is None
        else _lerp_points(traj.source_keypoints, i0, i1, a),
        source_keypoint_names=traj.source_keypoint_names,
    )


def _lerp_points(p: np.ndarray, i0: np.ndarray, i1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """(n, S, 3) points between frames i0 and i1 (n,) of p (T, S, 3) at fractions a (n,)."""
    return p[i0] + (p[i1] - p[i0]) * a[:, None, None]


def resample_box(box: dict, fps_src: float, fps: float) -> dict:
    """A support box with its source-frame segments converted to frames at `fps`."""
    r = fps / fps_src
    segments = [[int(round(a * r)), int(round(b * r))] for a, b in box.get("segments", [])]
    return {**box, "segments": segments}


def central_difference(x: np.ndarray, dt: float) -> np.ndarray:
    """d/dt along axis 0 by central differences, one-sided at the ends. x (T, ...)."""
    if x.shape[0] < 2:
        return np.zeros_like(x)
    v = np.empty_like(x)
    v[1:-1] = (x[2:] - x[:-2]) / (2 * dt)
    v[0] = (x[1] - x[0]) / dt
    v[-1] = (x[-1] - x[-2]) / dt
    return v


def angular_velocity(quat_w: np.ndarray, dt: float) -> np.ndarray:
    """World-frame angular velocity (T, ..., 3) rad/s from orientations (T, ..., 4) wxyz.

    Central difference through the SO(3) log: w_t = log(q_{t+1} q_{t-1}^-1) / (2 dt),
    one-sided at the ends.
    """
    if quat_w.shape[0] < 2:
        return np.zeros(quat_w.shape[:-1] + (3,))
    w = np.empty(quat_w.shape[:-1] + (3,))
    w[1:-1] = Q.log(Q.mul(quat_w[2:], Q.conj(quat_w[:-2]))) / (2 * dt)
    w[0] = Q.log(Q.mul(quat_w[1], Q.conj(quat_w[0]))) / dt
    w[-1] = Q.log(Q.mul(quat_w[-1], Q.conj(quat_w[-2]))) / dt
    return w


def library_frames(traj: RobotTrajectory, fps: float, fk: BatchedFK) -> dict[str, np.ndarray]:
    """All library fields (FRAME_FIELDS) of one clip at the library rate, float32."""
    traj = resample(traj, fps)
    dt = 1.0 / fps
    root_quat = _continuous(Q.canonical(Q.normalize(traj.root_quat)))
    joint_vel = central_difference(traj.joint_pos, dt)
    root_lin_vel = central_difference(traj.root_pos, dt)
    root_ang_vel = angular_velocity(root_quat, dt)
    # Body velocities follow from the root and joint velocities through the kinematic tree, so they
    # are consistent with joint_vel (what MuJoCo's mj_comVel would give for the same qvel).
    body_pos, body_quat, body_lin, body_ang = fk.with_velocities(
        traj.root_pos, root_quat, traj.joint_pos, root_lin_vel, root_ang_vel, joint_vel
    )
    out = {
        "root_pos": traj.root_pos,
        "root_quat": root_quat,
        "joint_pos": traj.joint_pos,
        "joint_vel": joint_vel,
        "body_pos_w": body_pos,
        "body_quat_w": body_quat,
        "body_lin_vel_w": body_lin,
        "body_ang_vel_w": body_ang,
    }
    out = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in out.items()}
    # Optional fields (schema 2), only when the trajectory has them: see `library.py`.
    if traj.flat_ground is not None:
        out["flat_ground"] = np.asarray(traj.flat_ground, dtype=bool)
    if traj.source_keypoints is not None:
        out["source_keypoints"] = np.ascontiguousarray(traj.source_keypoints, dtype=np.float32)
    return out


def _continuous(q: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions (T, ..., 4) are in the same hemisphere, w>=0 at frame 0."""
    q = q.copy()
    q[0] = Q.canonical(q[0])
    dots = np.sum(q[1:] * q[:-1], axis=-1)
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0), axis=0)
    q[1:] *= flips[..., None]
    return q
