"""Import robot trajectories from the formats users already have, and export to BeyondMimic.

- Unitree's LAFAN1 retargeting CSV: one row per frame, root xyz (m), root quaternion xyzw, 29 joint
  positions (rad) in Unitree's order; 30 fps, no header.
- GMR's pickle: dict with root_pos (T, 3), root_rot (T, 4) xyzw, dof_pos (T, 29), fps.
- BeyondMimic npz: fps, joint_pos (T, 29), body_pos_w (T, B, 3), body_quat_w (T, B, 4) wxyz, ...;
  the root pose is body 0 (pelvis) of body_pos_w / body_quat_w.

Quaternions are converted to wxyz here, at the file boundary.
"""

from __future__ import annotations

import os
import pickle
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from stubborn.motionlib import quat as Q
from stubborn.motionlib.library import LibraryError, MotionLibrary
from stubborn.motionlib.robot import load_robot_config
from stubborn.motionlib.trajectory import RobotTrajectory, resample

FORMATS = ("unitree-csv", "gmr-pkl", "beyondmimic-npz")


class TrajectoryFileError(ValueError):
    """A trajectory file could not be imported; the message names the file and the problem."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)


def detect_format(path: Path) -> str:
    ext = path.suffix.lower()
    return {".csv": "unitree-csv", ".pkl": "gmr-pkl", ".pickle": "gmr-pkl", ".npz": "beyondmimic-npz"}.get(ext, "")


def read_trajectory(path: str | os.PathLike, fmt: str | None = None, fps: float | None = None) -> RobotTrajectory:
    """Read one robot trajectory file. `fps` overrides the file's rate (CSV files have none: 30 Hz)."""
    path = Path(path)
    fmt = fmt or detect_format(path)
    if fmt not in FORMATS:
        raise TrajectoryFileError(path, f"unknown format {fmt or path.suffix!r}; use one of {', '.join(FORMATS)}")
    J = load_robot_config().num_joints
    if fmt == "unitree-csv":
        traj = _read_unitree_csv(path, J, fps or 30.0)
    elif fmt == "gmr-pkl":
        traj = _read_gmr(path, J, fps)
    else:
        traj = _read_beyondmimic(path, J, fps)
    try:
        traj.validate(J)
    except ValueError as exc:
        raise TrajectoryFileError(path, str(exc)) from None
    return traj


def _read_unitree_csv(path: Path, J: int, fps: float) -> RobotTrajectory:
    try:
        rows = np.loadtxt(path, delimiter=",", ndmin=2, dtype=np.float64)
    except ValueError as exc:
        raise TrajectoryFileError(path, f"not a numeric CSV ({exc})") from None
    width = 7 + J
    if rows.size == 0:
        raise TrajectoryFileError(path, "no frames")
    if rows.shape[1] != width:
        raise TrajectoryFileError(path, f"{rows.shape[1]} columns per row, expected {width} "
                           f"(root xyz, root quaternion xyzw, {J} joints)")
    return RobotTrajectory(path.stem, fps, rows[:, :3], Q.xyzw_to_wxyz(rows[:, 3:7]), rows[:, 7:],
                           source_file=str(path), source_format="unitree-csv")


def _read_gmr(path: Path, J: int, fps: float | None) -> RobotTrajectory:
    try:
        with open(path, "rb") as f:
            d = pickle.load(f)
    except Exception as exc:  # pickle raises many types for a non-pickle file
        raise TrajectoryFileError(path, f"not a readable pickle ({type(exc).__name__}: {exc})") from None
    if not isinstance(d, dict):
        raise TrajectoryFileError(path, f"expected a dict, found {type(d).__name__}")
    missing = [k for k in ("root_pos", "root_rot", "dof_pos") if k not in d]
    if missing:
        raise TrajectoryFileError(path, f"missing keys {missing} (GMR output has root_pos, root_rot, dof_pos, fps)")
    rate = fps or float(d.get("fps", 0) or 0)
    if rate <= 0:
        raise TrajectoryFileError(path, "no frame rate in the file; pass --fps")
    dof = np.asarray(d["dof_pos"], dtype=np.float64)
    if dof.ndim != 2 or dof.shape[1] != J:
        raise TrajectoryFileError(path, f"dof_pos has shape {dof.shape}, expected (T, {J})")
    return RobotTrajectory(path.stem, rate, np.asarray(d["root_pos"], np.float64),
                           Q.xyzw_to_wxyz(np.asarray(d["root_rot"], np.float64)), dof,
                           source_file=str(path), source_format="gmr-pkl")


def _read_beyondmimic(path: Path, J: int, fps: float | None) -> RobotTrajectory:
    try:
        d = np.load(path)
    except (ValueError, OSError, zipfile.BadZipFile) as exc:
        raise TrajectoryFileError(path, f"not an npz file ({exc})") from None
    missing = [k for k in ("fps", "joint_pos", "body_pos_w", "body_quat_w") if k not in d.files]
    if missing:
        raise TrajectoryFileError(path, f"missing keys {missing} (a BeyondMimic motion has fps, joint_pos, body_pos_w, body_quat_w)")
    rate = fps or float(np.asarray(d["fps"]).reshape(-1)[0])
    joint_pos = d["joint_pos"].astype(np.float64)
    if joint_pos.ndim != 2 or joint_pos.shape[1] != J:
        raise TrajectoryFileError(path, f"joint_pos has shape {joint_pos.shape}, expected (T, {J})")
    # Body 0 is the root (pelvis) in BeyondMimic files written from the G1 model.
    return RobotTrajectory(path.stem, rate, d["body_pos_w"][:, 0].astype(np.float64),
                           d["body_quat_w"][:, 0].astype(np.float64), joint_pos,
                           source_file=str(path), source_format="beyondmimic-npz")


def export_beyondmimic(lib: MotionLibrary, clip: str, out: str | os.PathLike, fps: float = 50.0) -> Path:
    """Write one clip of a library as a BeyondMimic motion npz (REFERENCE.md section 5 keys).

    Libraries at another rate are resampled through the writer's own pipeline so every field stays
    consistent. Written atomically.
    """
    from stubborn.motionlib.robot import BatchedFK, build_mj_model
    from stubborn.motionlib.trajectory import library_frames

    info = lib.clip(clip)
    f = lib.clip_fields(clip)
    to_np = lambda x: x.cpu().numpy() if hasattr(x, "cpu") else np.asarray(x)  # noqa: E731
    f = {k: to_np(v) for k, v in f.items()}
    if abs(lib.fps - fps) > 1e-9:
        traj = RobotTrajectory(info.name, lib.fps, f["root_pos"].astype(np.float64),
                               f["root_quat"].astype(np.float64), f["joint_pos"].astype(np.float64))
        f = library_frames(resample(traj, fps), fps, BatchedFK(build_mj_model()))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".npz", dir=out.parent)
    os.close(fd)
    try:
        np.savez(tmp, fps=np.array([fps]), joint_pos=f["joint_pos"], joint_vel=f["joint_vel"],
                 body_pos_w=f["body_pos_w"], body_quat_w=f["body_quat_w"],
                 body_lin_vel_w=f["body_lin_vel_w"], body_ang_vel_w=f["body_ang_vel_w"],
                 joint_names=np.array(lib.joint_names), body_names=np.array(lib.body_names))
        os.replace(tmp, out)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return out


__all__ = ["FORMATS", "TrajectoryFileError", "LibraryError", "detect_format", "export_beyondmimic", "read_trajectory"]
