"""The frame-indexed motion library (HDF5): schema, writer and reader.

Layout of a library file (schema version 1)::

    /                  attrs: schema_version, fps, joint_names, body_names, robot_name,
                              robot_fingerprint, writer, num_frames, runs (JSON list of the
                              command and resolved configuration of each run that wrote clips)
    /frames/<field>    one dataset per FRAME_FIELDS entry, (N, ...) float32, all clips
                       concatenated along axis 0 (global frame index)
    /clips/name        (C,) str      clip name, unique
    /clips/source_file (C,) str
    /clips/source_format (C,) str
    /clips/source_fps  (C,) float64  Hz
    /clips/start       (C,) int64    first global frame
    /clips/length      (C,) int64    frames at the library rate
    /clips/quality     (C,) str      JSON object of per-clip quality metrics

Writes are atomic: the writer works on a temporary file next to the target and renames it over
the target when it is committed, so a crash or an interrupted run never leaves a half-written
library, and an existing library stays valid until the rename.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

import stubborn
from stubborn.motionlib.robot import BatchedFK, body_names, build_mj_model
from stubborn.motionlib.robot import RobotConfig, load_robot_config
from stubborn.motionlib.trajectory import FRAME_FIELDS, RobotTrajectory, library_frames

SCHEMA_VERSION = 1
DEFAULT_FPS = 50.0
_READ_BLOCK = 65536  # frames per read when loading a library
_STR = h5py.string_dtype()
_CLIP_COLUMNS = {
    "name": _STR,
    "source_file": _STR,
    "source_format": _STR,
    "source_fps": np.float64,
    "start": np.int64,
    "length": np.int64,
    "quality": _STR,
}


class LibraryError(ValueError):
    """A motion library is unusable. The message names the file (and clip) and what to do."""

    def __init__(self, path: str | os.PathLike, problem: str, clip: str | None = None):
        where = str(path) + (f", clip {clip!r}" if clip else "")
        super().__init__(f"{where}: {problem}")
        self.path = str(path)
        self.clip = clip


@dataclass
class ClipInfo:
    """One row of the clip table."""

    name: str
    source_file: str
    source_format: str
    source_fps: float
    start: int
    length: int
    quality: dict = field(default_factory=dict)

    @property
    def stop(self) -> int:
        return self.start + self.length


def _frame_shapes(num_joints: int, num_bodies: int) -> dict[str, tuple[int, ...]]:
    J, B = num_joints, num_bodies
    return {
        "root_pos": (3,), "root_quat": (4,), "joint_pos": (J,), "joint_vel": (J,),
        "body_pos_w": (B, 3), "body_quat_w": (B, 4), "body_lin_vel_w": (B, 3), "body_ang_vel_w": (B, 3),
    }


class LibraryWriter:
    """Adds clips to a library, atomically.

    Usage::

        with LibraryWriter("lib.h5", append=True) as w:
            w.add(traj)          # resample + FK + velocities, written to a temp file
        # leaving the block commits (renames the temp file over lib.h5); an exception aborts
        # unless the exception is a KeyboardInterrupt, which commits the clips already added.

    `append=True` keeps the clips of an existing library (it must have the same robot
    fingerprint and fps); `overwrite=True` replaces it; neither with an existing file is an error.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        fps: float = DEFAULT_FPS,
        append: bool = False,
        overwrite: bool = False,
        robot: RobotConfig | None = None,
    ):
        self.path = Path(path)
        self.robot = robot or load_robot_config()
        self.model = build_mj_model(self.robot)
        self.fk = BatchedFK(self.model, self.robot)
        self.body_names = body_names(self.model)
        self.fps = float(fps)
        exists = self.path.exists()
        if exists and not (append or overwrite):
            raise LibraryError(self.path, "exists; pass --append/--resume to add clips or --overwrite to replace it")
        if exists and append:
            existing = MotionLibrary.open(self.path, fields=())  # validates schema and robot
            if existing.fingerprint != self.robot.fingerprint:
                raise LibraryError(
                    self.path,
                    f"was written for robot {existing.fingerprint}, this robot is {self.robot.fingerprint}; "
                    "libraries of different robots cannot be mixed",
                )
            if abs(existing.fps - self.fps) > 1e-9:
                raise LibraryError(self.path, f"is at {existing.fps} Hz, cannot append clips at {self.fps} Hz")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(tmp)
        self._closed = True  # until the temp file is open, there is nothing to abort
        if exists and append:
            shutil.copyfile(self.path, self._tmp)
            self._h5 = h5py.File(self._tmp, "r+")
        else:
            self._h5 = h5py.File(self._tmp, "w")
            self._init_file()
        self._closed = False
        self._names = set(self._h5["clips/name"].asstr()[...].tolist())

    # -- file layout -------------------------------------------------------------------------
    def _init_file(self) -> None:
        h = self._h5
        h.attrs.update(
            schema_version=SCHEMA_VERSION,
            fps=self.fps,
            joint_names=json.dumps(list(self.robot.joint_names)),
            body_names=json.dumps(self.body_names),
            robot_name=self.robot.name,
            robot_fingerprint=self.robot.fingerprint,
            writer=f"stubborn {stubborn.__version__}",
            num_frames=0,
        )
        frames = h.create_group("frames")
        for key, shape in _frame_shapes(self.robot.num_joints, len(self.body_names)).items():
            chunk = max(1, 65536 // int(np.prod(shape)))
            frames.create_dataset(key, shape=(0, *shape), maxshape=(None, *shape), dtype=np.float32,
                                  chunks=(chunk, *shape))
        clips = h.create_group("clips")
        for key, dtype in _CLIP_COLUMNS.items():
            clips.create_dataset(key, shape=(0,), maxshape=(None,), dtype=dtype, chunks=(256,))

    # -- adding clips --------------------------------------------------------------------------
    def has_clip(self, name: str) -> bool:
        return name in self._names

    def add(self, traj: RobotTrajectory) -> ClipInfo:
        """Resample `traj` to the library rate, derive all fields and append them as a new clip."""
        if traj.name in self._names:
            raise LibraryError(self.path, "a clip of this name is already in the library "
                               "(use --resume to skip it or --overwrite to rebuild)", clip=traj.name)
        try:
            traj.validate(self.robot.num_joints)
        except ValueError as exc:
            raise LibraryError(traj.source_file or self.path, str(exc), clip=traj.name) from None
        frames = library_frames(traj, self.fps, self.fk)
        return self.add_frames(traj, frames)

    def add_frames(self, traj: RobotTrajectory, frames: dict[str, np.ndarray]) -> ClipInfo:
        """Append precomputed library fields (e.g. from another process) as a new clip."""
        if traj.name in self._names:
            raise LibraryError(self.path, "a clip of this name is already in the library", clip=traj.name)
        n = frames["root_pos"].shape[0]
        start = int(self._h5.attrs["num_frames"])
        for key in FRAME_FIELDS:
            ds = self._h5["frames"][key]
            ds.resize(start + n, axis=0)
            ds[start:] = frames[key]
        info = ClipInfo(traj.name, str(traj.source_file), traj.source_format, float(traj.fps), start, n,
                        {k: float(v) for k, v in traj.quality.items()})
        clips = self._h5["clips"]
        c = clips["name"].shape[0]
        for key in _CLIP_COLUMNS:
            clips[key].resize(c + 1, axis=0)
        row = {**info.__dict__, "quality": json.dumps(info.quality)}
        for key in _CLIP_COLUMNS:
            clips[key][c] = row[key]
        self._h5.attrs["num_frames"] = start + n
        self._names.add(traj.name)
        return info

    def record_run(self, command: str, config: dict) -> None:
        """Append this run's resolved configuration to the library's `runs` attribute (a JSON list
        of {command, config, writer, time}), so every library says how each of its clips was made."""
        runs = json.loads(self._h5.attrs.get("runs", "[]"))
        runs.append({"command": command, "config": config, "writer": f"stubborn {stubborn.__version__}",
                     "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        self._h5.attrs["runs"] = json.dumps(runs, default=str)

    # -- commit / abort ------------------------------------------------------------------------
    def commit(self) -> None:
        if self._closed:
            return
        self._h5.flush()
        self._h5.close()
        os.replace(self._tmp, self.path)
        self._closed = True

    def abort(self) -> None:
        if getattr(self, "_closed", True):
            return
        self._h5.close()
        self._tmp.unlink(missing_ok=True)
        self._closed = True

    def __enter__(self) -> "LibraryWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.commit()
        else:
            self.abort()

    def __del__(self) -> None:  # an abandoned writer never leaves its temp file behind
        try:
            self.abort()
        except Exception:
            pass


class MotionLibrary:
    """A motion library held in memory, ready for batched gathers (the trainer's hot path).

    Fields are loaded into one packed float32 array (N, F) so that a gather of every field for a
    batch of global frames is a single index operation; `gather` returns views into the result.
    """

    def __init__(self, path: Path, attrs: dict, clips: list[ClipInfo], packed, layout, device):
        self.path = path
        self.schema_version = int(attrs["schema_version"])
        self.fps = float(attrs["fps"])
        self.joint_names: list[str] = json.loads(attrs["joint_names"])
        self.all_body_names: list[str] = json.loads(attrs["body_names"])
        self.robot_name = str(attrs["robot_name"])
        self.fingerprint = str(attrs["robot_fingerprint"])
        self.writer = str(attrs["writer"])
        self.runs: list[dict] = json.loads(attrs.get("runs", "[]"))  # how the clips were made
        self.num_frames = int(attrs["num_frames"])
        self.clips = clips
        self.packed = packed  # (N, F) float32, numpy or torch
        self.layout = layout  # field -> (column slice, per-frame shape)
        self.device = device
        starts = np.array([c.start for c in clips], dtype=np.int64)
        lengths = np.array([c.length for c in clips], dtype=np.int64)
        clip_of = np.repeat(np.arange(len(clips)), lengths)
        local = np.arange(self.num_frames) - np.repeat(starts, lengths)
        left = np.repeat(lengths, lengths) - local - 1
        self.clip_index = self._as_backend(clip_of)  # (N,) clip of every global frame
        self.local_frame = self._as_backend(local)  # (N,) frame within its clip
        self.frames_left = self._as_backend(left)  # (N,) frames after this one in its clip
        self.clip_start = self._as_backend(starts)
        self.clip_length = self._as_backend(lengths)
        self.body_names: list[str] = []

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps

    def clip(self, name: str) -> ClipInfo:
        for c in self.clips:
            if c.name == name:
                return c
        raise LibraryError(self.path, f"no clip named {name!r}; the library has: "
                           + ", ".join(c.name for c in self.clips[:20]) + (" ..." if len(self.clips) > 20 else ""))

    def _as_backend(self, x: np.ndarray):
        if self.device is None:
            return x
        import torch

        return torch.as_tensor(x, device=self.device)

    # -- opening -------------------------------------------------------------------------------
    @classmethod
    def open(
        cls,
        path: str | os.PathLike,
        *,
        fields: tuple[str, ...] | list[str] | None = None,
        bodies: list[str] | None = None,
        device: str | None = None,
        expected_fingerprint: str | None = None,
        check_finite: bool = True,
    ) -> "MotionLibrary":
        """Open and validate a library.

        fields: which FRAME_FIELDS to load (default all; () loads only the clip table).
        bodies: subset of body names for the body_* fields (default all, in file order).
        device: None for numpy arrays, or a torch device ("cpu", "cuda") for torch tensors.
        expected_fingerprint: refuse a library written for another robot.
        """
        path = Path(path)
        if not path.exists():
            raise LibraryError(path, "no such file")
        if not h5py.is_hdf5(path):
            raise LibraryError(path, "is not an HDF5 file (a Stubborn motion library is written by `stubborn retarget` "
                               "or `stubborn import-motion`)")
        fields = FRAME_FIELDS if fields is None else tuple(fields)
        for f in fields:
            if f not in FRAME_FIELDS:
                raise LibraryError(path, f"unknown field {f!r}; fields are {', '.join(FRAME_FIELDS)}")
        with h5py.File(path, "r") as h:
            attrs = dict(h.attrs)
            for key in ("schema_version", "fps", "joint_names", "body_names", "robot_fingerprint", "num_frames"):
                if key not in attrs:
                    raise LibraryError(path, f"missing attribute {key!r}: not a Stubborn motion library")
            attrs.setdefault("robot_name", "")
            attrs.setdefault("writer", "")
            if int(attrs["schema_version"]) != SCHEMA_VERSION:
                raise LibraryError(path, f"schema version {attrs['schema_version']}, this Stubborn reads "
                                   f"version {SCHEMA_VERSION}; rebuild the library with this version")
            if expected_fingerprint and attrs["robot_fingerprint"] != expected_fingerprint:
                raise LibraryError(path, f"was written for robot {attrs['robot_fingerprint']}, expected "
                                   f"{expected_fingerprint}")
            n = int(attrs["num_frames"])
            J = len(json.loads(attrs["joint_names"]))
            all_bodies = json.loads(attrs["body_names"])
            shapes = _frame_shapes(J, len(all_bodies))
            for key in FRAME_FIELDS:
                if f"frames/{key}" not in h:
                    raise LibraryError(path, f"missing dataset frames/{key}")
                ds = h[f"frames/{key}"]
                if ds.shape != (n, *shapes[key]):
                    raise LibraryError(path, f"dataset frames/{key} has shape {ds.shape}, expected {(n, *shapes[key])}")
            for key in _CLIP_COLUMNS:
                if f"clips/{key}" not in h:
                    raise LibraryError(path, f"missing dataset clips/{key}")
            clips = _read_clip_table(h, path, n)

            body_idx = list(range(len(all_bodies)))
            if bodies is not None:
                missing = [b for b in bodies if b not in all_bodies]
                if missing:
                    raise LibraryError(path, f"bodies not in the library: {missing}")
                body_idx = [all_bodies.index(b) for b in bodies]
            layout, width = {}, 0
            for key in fields:
                shape = shapes[key]
                if key.startswith("body_"):
                    shape = (len(body_idx), shape[1])
                size = int(np.prod(shape))
                layout[key] = (slice(width, width + size), shape)
                width += size
            packed = np.empty((n, width), dtype=np.float32)
            # Read in blocks of frames so the peak memory stays close to the packed array's size.
            for key in fields:
                cols, _ = layout[key]
                ds = h[f"frames/{key}"]
                block = ds.chunks[0] * max(1, _READ_BLOCK // ds.chunks[0]) if ds.chunks else _READ_BLOCK
                # One reused buffer per field: fresh arrays per block would page-fault the data twice.
                buf = np.empty((min(block, n), *ds.shape[1:]), dtype=np.float32)
                for lo in range(0, n, block):
                    m = min(block, n - lo)
                    ds.read_direct(buf, source_sel=np.s_[lo:lo + m], dest_sel=np.s_[:m])
                    data = buf[:m]
                    if key.startswith("body_") and bodies is not None:
                        data = data[:, body_idx]
                    data = data.reshape(data.shape[0], -1)
                    if check_finite and not np.isfinite(data.sum(axis=1, dtype=np.float64)).all():
                        _raise_not_finite(path, key, data, lo, clips)
                    packed[lo:lo + data.shape[0], cols] = data
        if device is not None:
            import torch

            packed = torch.from_numpy(packed).to(device)
        lib = cls(path, attrs, clips, packed, layout, device)
        lib.body_names = [all_bodies[i] for i in body_idx]
        return lib

    # -- frame indexing ------------------------------------------------------------------------
    def clip_and_frame(self, global_frame):
        """Global frame index (any shape) -> (clip index, frame within the clip)."""
        return self.clip_index[global_frame], self.local_frame[global_frame]

    def field(self, key: str):
        """A whole field, (N, ...) view into the packed array."""
        cols, shape = self.layout[key]
        return self.packed[:, cols].reshape(self.num_frames, *shape)

    def gather(self, global_frame) -> dict:
        """Every loaded field at a batch of global frames (E,): dict of (E, ...) arrays/tensors.

        One index operation on the packed array, then reshaped views per field.
        """
        if self.device is None:
            rows = self.packed[global_frame]
        else:
            import torch

            rows = torch.index_select(self.packed, 0, global_frame.reshape(-1))
        n = rows.shape[0]
        return {key: rows[:, cols].reshape(n, *shape) for key, (cols, shape) in self.layout.items()}

    def clip_fields(self, name: str) -> dict:
        c = self.clip(name)
        return self.gather(np.arange(c.start, c.stop) if self.device is None else
                           self._as_backend(np.arange(c.start, c.stop)))


def _raise_not_finite(path: Path, key: str, data: np.ndarray, first: int, clips: list[ClipInfo]) -> None:
    # A row sum is non-finite iff a value in it is NaN/Inf (finite float32 sums cannot overflow
    # float64), so the cheap check above only falls through to this exact search on failure.
    frame = first + int(np.argmax(~np.isfinite(data).all(axis=1)))
    clip = next((c for c in clips if c.start <= frame < c.stop), None)
    local = frame - clip.start if clip else frame
    raise LibraryError(path, f"{key} is NaN or Inf at frame {local} (global frame {frame}); "
                       "re-create this clip", clip=clip.name if clip else None)


def _read_clip_table(h: h5py.File, path: Path, num_frames: int) -> list[ClipInfo]:
    g = h["clips"]
    cols = {k: (g[k].asstr()[...] if _CLIP_COLUMNS[k] is _STR else g[k][...]) for k in _CLIP_COLUMNS}
    count = len(cols["name"])
    if any(len(v) != count for v in cols.values()):
        raise LibraryError(path, "clip table columns have different lengths")
    clips, expect = [], 0
    for i in range(count):
        name = str(cols["name"][i])
        start, length = int(cols["start"][i]), int(cols["length"][i])
        if length <= 0:
            raise LibraryError(path, "clip is empty (0 frames)", clip=name)
        if start != expect:
            raise LibraryError(path, f"clip starts at frame {start}, expected {expect}: clip table corrupt", clip=name)
        expect = start + length
        clips.append(ClipInfo(name, str(cols["source_file"][i]), str(cols["source_format"][i]),
                              float(cols["source_fps"][i]), start, length, json.loads(cols["quality"][i] or "{}")))
    if expect != num_frames:
        raise LibraryError(path, f"clip table covers {expect} frames, the file has {num_frames}")
    return clips
