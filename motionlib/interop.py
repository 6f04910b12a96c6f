"""Import robot trajectories from the formats users already have; export motion files that
mjlab's and BeyondMimic's trainers read.

- Unitree's LAFAN1 retargeting CSV: one row per frame, root xyz (m), root quaternion xyzw, 29 joint
  positions (rad) in Unitree's order; 30 fps, no header.
- GMR's pickle: dict with root_pos (T, 3), root_rot (T, 4) xyzw, dof_pos (T, 29), fps.
- Motion npz (the keys BeyondMimic defined; mjlab reads the same): fps, joint_pos (T, J),
  joint_vel, body_pos_w (T, B, 3), body_quat_w (T, B, 4) wxyz, body_lin_vel_w, body_ang_vel_w.
  Which bodies and joints the axes hold, and in which order, is the consumer's *layout*
  (`data/motion_formats.toml`): mjlab's G1 (30 bodies, MJCF order, Unitree joint order) or
  Isaac Lab's articulation as BeyondMimic saves it (30 bodies and 29 joints, breadth-first).
  Files written by Stubborn also carry `body_names` / `joint_names`.

Quaternions are converted to wxyz here, at the file boundary.
"""

from __future__ import annotations

import functools
import os
import pickle
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import quat as Q
from .files import atomic_write
from .library.reader import MotionLibrary
from .library.schema import LibraryError
from .robot import data_path, load_robot_config
from .trajectory import RobotTrajectory, resample

FORMATS = ("unitree-csv", "gmr-pkl", "motion-npz")  # motion-npz: mjlab or BeyondMimic layout
EXPORT_LAYOUTS = ("mjlab", "beyondmimic")
DEFAULT_EXPORT_LAYOUT = "mjlab"
# Files from older Stubborn versions hold all bodies of our model, in our (MuJoCo) order.
STUBBORN_LAYOUT = "stubborn"
_NPZ_KEYS = (
    "fps",
    "joint_pos",
    "joint_vel",
    "body_pos_w",
    "body_quat_w",
    "body_lin_vel_w",
    "body_ang_vel_w",
)
# A layout guessed from the geometry must reproduce the file's body positions this closely.
_DETECT_TOL_M = 1e-3


class TrajectoryFileError(ValueError):
    """A trajectory file could not be imported; the message names the file and the problem."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)


@dataclass(frozen=True)
class MotionLayout:
    """Which bodies and joints a consumer's motion npz holds, in its order (see the data file)."""

    name: str
    description: str
    fps: float  # Hz, the rate the consumer plays files at
    anchor_body: str
    body_names: tuple[str, ...]
    joint_names: tuple[str, ...]
    tracked_bodies: tuple[str, ...]


@functools.lru_cache(maxsize=1)
def motion_layouts() -> dict[str, MotionLayout]:
    """The export layouts of `data/motion_formats.toml`, plus Stubborn's own (all bodies)."""
    with open(data_path("motion_formats.toml"), "rb") as f:
        raw = tomllib.load(f)
    layouts = {
        name: MotionLayout(
            name,
            d["description"],
            float(d["fps"]),
            d["anchor_body"],
            tuple(d["body_names"]),
            tuple(d["joint_names"]),
            tuple(d["tracked_bodies"]),
        )
        for name, d in raw.items()
    }
    from .robot import body_names, build_mj_model

    cfg = load_robot_config()
    layouts[STUBBORN_LAYOUT] = MotionLayout(
        STUBBORN_LAYOUT,
        "Stubborn's library order: every body of its G1 model, Unitree joint order",
        50.0,
        cfg.anchor_body,
        tuple(body_names(build_mj_model())),
        tuple(cfg.joint_names),
        layouts[DEFAULT_EXPORT_LAYOUT].tracked_bodies,
    )
    return layouts


def detect_format(path: Path) -> str:
    ext = path.suffix.lower()
    return {
        ".csv": "unitree-csv",
        ".pkl": "gmr-pkl",
        ".pickle": "gmr-pkl",
        ".npz": "motion-npz",
    }.get(ext, "")


def read_trajectory(
    path: str | os.PathLike,
    fmt: str | None = None,
    fps: float | None = None,
    layout: str | None = None,
) -> RobotTrajectory:
    """Read one robot trajectory file. `fps` overrides the file's rate (CSV files have none: 30 Hz).

    `layout` (npz only) names the body/joint layout of a file without `body_names`/`joint_names`;
    by default it is detected from the body count and, where two layouts have the same count,
    from which one's joint order reproduces the file's body positions through our kinematics.
    """
    path = Path(path)
    fmt = fmt or detect_format(path)
    if fmt not in FORMATS:
        raise TrajectoryFileError(
            path, f"unknown format {fmt or path.suffix!r}; use one of {', '.join(FORMATS)}"
        )
    if layout is not None and layout not in motion_layouts():
        raise TrajectoryFileError(
            path, f"unknown layout {layout!r}; use one of {', '.join(motion_layouts())}"
        )
    J = load_robot_config().num_joints
    if fmt == "unitree-csv":
        traj = _read_unitree_csv(path, J, fps or 30.0)
    elif fmt == "gmr-pkl":
        traj = _read_gmr(path, J, fps)
    else:
        traj = _read_npz(path, fps, layout)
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
        raise TrajectoryFileError(
            path,
            f"{rows.shape[1]} columns per row, expected {width} "
            f"(root xyz, root quaternion xyzw, {J} joints)",
        )
    return RobotTrajectory(
        path.stem,
        fps,
        rows[:, :3],
        Q.xyzw_to_wxyz(rows[:, 3:7]),
        rows[:, 7:],
        source_file=str(path),
        source_format="unitree-csv",
    )


def _read_gmr(path: Path, J: int, fps: float | None) -> RobotTrajectory:
    try:
        with open(path, "rb") as f:
            d = pickle.load(f)
    except Exception as exc:  # pickle raises many types for a non-pickle file
        raise TrajectoryFileError(
            path, f"not a readable pickle ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(d, dict):
        raise TrajectoryFileError(path, f"expected a dict, found {type(d).__name__}")
    missing = [k for k in ("root_pos", "root_rot", "dof_pos") if k not in d]
    if missing:
        raise TrajectoryFileError(
            path, f"missing keys {missing} (GMR output has root_pos, root_rot, dof_pos, fps)"
        )
    rate = fps or float(d.get("fps", 0) or 0)
    if rate <= 0:
        raise TrajectoryFileError(path, "no frame rate in the file; pass --fps")
    dof = np.asarray(d["dof_pos"], dtype=np.float64)
    if dof.ndim != 2 or dof.shape[1] != J:
        raise TrajectoryFileError(path, f"dof_pos has shape {dof.shape}, expected (T, {J})")
    return RobotTrajectory(
        path.stem,
        rate,
        np.asarray(d["root_pos"], np.float64),
        Q.xyzw_to_wxyz(np.asarray(d["root_rot"], np.float64)),
        dof,
        source_file=str(path),
        source_format="gmr-pkl",
    )


def _read_npz(path: Path, fps: float | None, layout: str | None) -> RobotTrajectory:
    try:
        d = dict(np.load(path))
    except (ValueError, OSError, zipfile.BadZipFile) as exc:
        raise TrajectoryFileError(path, f"not an npz file ({exc})") from None
    missing = [k for k in ("fps", "joint_pos", "body_pos_w", "body_quat_w") if k not in d]
    if missing:
        raise TrajectoryFileError(
            path,
            f"missing keys {missing} (a motion npz has "
            "fps, joint_pos, body_pos_w, body_quat_w, ...)",
        )
    joint_pos = d["joint_pos"].astype(np.float64)  # (T, J) rad, file order
    body_pos = d["body_pos_w"].astype(np.float64)  # (T, B, 3) m, file order
    body_quat = d["body_quat_w"].astype(np.float64)  # (T, B, 4) wxyz, file order
    if joint_pos.ndim != 2 or body_pos.ndim != 3 or body_quat.shape[:2] != body_pos.shape[:2]:
        raise TrajectoryFileError(
            path,
            f"joint_pos {joint_pos.shape}, body_pos_w {body_pos.shape}"
            f", body_quat_w {body_quat.shape}: expected (T, J), (T, B, 3), "
            "(T, B, 4)",
        )
    if "body_names" in d and "joint_names" in d:
        bodies, joints = [str(n) for n in d["body_names"]], [str(n) for n in d["joint_names"]]
        name = "named"
        if layout is not None:
            want = motion_layouts()[layout]
            if (tuple(bodies), tuple(joints)) != (want.body_names, want.joint_names):
                raise TrajectoryFileError(
                    path,
                    f"its body_names/joint_names are not the "
                    f"{layout!r} layout; leave out the layout to use them",
                )
            name = layout
        else:
            name = _layout_named(bodies, joints) or name
    else:
        name = layout or _detect_layout(path, joint_pos, body_pos, body_quat)
        bodies = list(motion_layouts()[name].body_names)
        joints = list(motion_layouts()[name].joint_names)
    if body_pos.shape[1] != len(bodies) or joint_pos.shape[1] != len(joints):
        raise TrajectoryFileError(
            path,
            f"{body_pos.shape[1]} bodies and {joint_pos.shape[1]} "
            f"joints, but the {name!r} layout has {len(bodies)} and "
            f"{len(joints)}",
        )
    cfg = load_robot_config()
    lost = [n for n in cfg.joint_names if n not in joints]
    if lost or cfg.root_body not in bodies:
        raise TrajectoryFileError(
            path, f"the file lacks {lost or [cfg.root_body]}, which the G1 needs"
        )
    cols = [joints.index(n) for n in cfg.joint_names]
    root = bodies.index(cfg.root_body)
    rate = fps or float(np.asarray(d["fps"]).reshape(-1)[0])
    return RobotTrajectory(
        path.stem,
        rate,
        body_pos[:, root],
        body_quat[:, root],
        joint_pos[:, cols],
        source_file=str(path),
        source_format=f"npz ({name} layout)",
    )


def _layout_named(bodies: list[str], joints: list[str]) -> str | None:
    for name, lay in motion_layouts().items():
        if (tuple(bodies), tuple(joints)) == (lay.body_names, lay.joint_names):
            return name
    return None


def _detect_layout(
    path: Path, joint_pos: np.ndarray, body_pos: np.ndarray, body_quat: np.ndarray
) -> str:
    """The layout of an npz without names: by body count, then by which joint order's forward
    kinematics reproduces the file's body positions (mjlab's and BeyondMimic's both have 30)."""
    B, J = body_pos.shape[1], joint_pos.shape[1]
    layouts = motion_layouts()
    candidates = [
        n for n, lay in layouts.items() if len(lay.body_names) == B and len(lay.joint_names) == J
    ]
    if not candidates:
        known = ", ".join(f"{n} ({len(x.body_names)})" for n, x in layouts.items())
        raise TrajectoryFileError(
            path, f"{B} bodies and no body_names: not a layout Stubborn knows ({known})"
        )
    if len(candidates) == 1:
        return candidates[0]
    errors = {n: _fk_error(layouts[n], joint_pos, body_pos, body_quat) for n in candidates}
    best = min(errors, key=errors.get)
    if errors[best] > _DETECT_TOL_M:
        tried = ", ".join(f"{n} {e * 1000:.1f} mm" for n, e in errors.items())
        raise TrajectoryFileError(
            path,
            f"no known layout reproduces its body positions "
            f"(worst body error: {tried}); pass the layout explicitly",
        )
    return best


def _fk_error(
    layout: MotionLayout, joint_pos: np.ndarray, body_pos: np.ndarray, body_quat: np.ndarray
) -> float:
    """Worst body position error (m) of our FK on a few frames, reading the file as `layout`."""
    from .robot import BatchedFK, build_mj_model

    cfg = load_robot_config()
    if layout.body_names[0] != cfg.root_body:
        return float("inf")
    frames = np.unique(np.linspace(0, len(joint_pos) - 1, 8).astype(int))
    fk = BatchedFK(build_mj_model())
    cols = [layout.joint_names.index(n) for n in cfg.joint_names]
    # Body 0 is the root in every layout, so the root pose is known before the layout is.
    pos, _ = fk(body_pos[frames, 0], body_quat[frames, 0], joint_pos[frames][:, cols])
    sel = [fk.body_names.index(n) for n in layout.body_names]
    return float(np.abs(pos[:, sel] - body_pos[frames]).max())


def export_motion(
    lib: MotionLibrary,
    clip: str,
    out: str | os.PathLike,
    layout: str = DEFAULT_EXPORT_LAYOUT,
    fps: float | None = None,
) -> Path:
    """Write one clip of a library as a motion npz in a consumer's layout (`EXPORT_LAYOUTS`).

    Bodies and joints are picked and ordered as that consumer indexes them; `fps` defaults to
    the layout's rate. A library at another rate is resampled through the writer's own pipeline so
    every field stays consistent. Written atomically.
    """
    from .robot import BatchedFK, build_mj_model
    from .trajectory import library_frames

    if layout not in EXPORT_LAYOUTS:
        raise ValueError(
            f"unknown export format {layout!r}; use one of {', '.join(EXPORT_LAYOUTS)}"
        )
    lay = motion_layouts()[layout]
    fps = fps or lay.fps
    if not fps > 0:
        raise ValueError(f"--fps must be positive, got {fps}")
    lost = [n for n in lay.body_names if n not in lib.body_names]
    lost += [n for n in lay.joint_names if n not in lib.joint_names]
    if lost:
        raise LibraryError(lib.path, f"the library has no {lost} (needed by the {layout} layout)")
    info = lib.clip(clip)
    f = lib.clip_fields(clip)
    f = {k: v.cpu().numpy() if hasattr(v, "cpu") else np.asarray(v) for k, v in f.items()}
    names = list(lib.body_names)  # the body axis of f
    if abs(lib.fps - fps) > 1e-9:
        traj = RobotTrajectory(
            info.name,
            lib.fps,
            f["root_pos"].astype(np.float64),
            f["root_quat"].astype(np.float64),
            f["joint_pos"].astype(np.float64),
        )
        fk = BatchedFK(build_mj_model())
        f = library_frames(resample(traj, fps), fps, fk)
        names = list(fk.body_names)
    bodies = [names.index(n) for n in lay.body_names]
    joints = [list(lib.joint_names).index(n) for n in lay.joint_names]
    arrays = {
        # BeyondMimic's csv_to_npz writes an integer rate, mjlab's a float one.
        "fps": np.array([fps]) if fps != int(fps) or layout == "mjlab" else np.array([int(fps)]),
        "joint_pos": f["joint_pos"][:, joints],
        "joint_vel": f["joint_vel"][:, joints],
        **{k: f[k][:, bodies] for k in _NPZ_KEYS[3:]},
        "joint_names": np.array(lay.joint_names),
        "body_names": np.array(lay.body_names),
    }
    size = sum(a.nbytes for a in arrays.values())
    return atomic_write(out, lambda tmp: np.savez(tmp, **arrays), size=size, suffix=".tmp.npz")


__all__ = [
    "DEFAULT_EXPORT_LAYOUT",
    "EXPORT_LAYOUTS",
    "FORMATS",
    "LibraryError",
    "MotionLayout",
    "TrajectoryFileError",
    "detect_format",
    "export_motion",
    "motion_layouts",
    "read_trajectory",
]
