"""The writer: clips resampled, derived, checked and added to a library, atomically.

Writes are atomic: the writer works on a temporary file next to the target and renames it over
the target when it is committed, so a crash or an interrupted run never leaves a half-written
library, and an existing library stays valid until the rename. One writer at a time holds the
library's lock (:mod:`..lock`); a writer that adds nothing creates nothing.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from ... import __version__
from ..lock import LockHeld, WriterLock
from ..robot import BatchedFK, RobotConfig, body_names, build_mj_model, load_robot_config
from ..trajectory import FRAME_FIELDS, RobotTrajectory, library_frames, resample_box
from .checks import ValueChecks, check_values, model_joint_limits
from .integrity import digest, find_damage, read_columns
from .reader import MotionLibrary
from .schema import (
    CHUNK_VALUES,
    CLIP_COLUMNS,
    DEFAULT_FPS,
    SCHEMA_VERSION,
    ClipInfo,
    LibraryError,
    create_dataset,
    frame_shapes,
)
from .support import init_support, support_frames, upgrade_to_v2, write_support


class LibraryWriter:
    """Adds clips to a library, atomically, one writer at a time.

    Usage::

        with LibraryWriter("lib.h5", append=True) as w:
            w.add(traj)          # resample + FK + velocities, written to a temp file
        # leaving the block commits (renames the temp file over lib.h5); an exception aborts
        # unless the exception is a KeyboardInterrupt, which commits the clips already added.

    `append=True` keeps the clips of an existing library (it must have the same robot
    fingerprint and fps); `overwrite=True` replaces it; neither with an existing file is an error.
    Appending drops the clips that damaged chunks cover (listed in `dropped`, so they can be
    written again) and rewrites a library without checksums with them.

    The writer holds the library's lock from construction to commit/abort: a second writer
    refuses naming this process; a lock left by a killed writer is taken over (`stale_lock`) and
    the temporary files it left are removed. Nothing is created until the first clip is added;
    a writer that adds no clip leaves the target as it was. A new library gets the permissions
    the umask gives; a rewritten one keeps the old file's.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        fps: float = DEFAULT_FPS,
        append: bool = False,
        overwrite: bool = False,
        robot: RobotConfig | None = None,
        checks: ValueChecks | None = None,
    ):
        self.path = Path(path)
        self.fps = float(fps)
        self.checks = checks or ValueChecks()
        self._h5: h5py.File | None = None
        self._tmp: Path | None = None
        self._runs: list[dict] = []
        self.clips_added = 0
        if self.path.is_dir():
            raise LibraryError(
                self.path,
                f"is a directory; give the library's file name, e.g. {self.path / 'motions.h5'}",
            )
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = WriterLock(self.path)
        try:
            self._lock.acquire()
        except LockHeld as exc:
            raise LibraryError(
                self.path,
                f"is being written by {exc.holder.describe()}; wait for it to "
                f"finish (if no such process is running, delete {exc.lock_path})",
            ) from None
        try:
            self._setup(append, overwrite, robot)
        except BaseException:
            self._lock.release()
            raise

    def _setup(self, append: bool, overwrite: bool, robot: RobotConfig | None) -> None:
        self.stale_lock = self._lock.stale  # holder record of a killed writer, if any
        # We hold the lock, so no other writer is working: any temp file of this library is a
        # leftover of a killed run.
        self.removed_temp_files = sorted(self.path.parent.glob(f".{self.path.name}.*.tmp"))
        for p in self.removed_temp_files:
            p.unlink(missing_ok=True)
        self.robot = robot or load_robot_config()
        self.model = build_mj_model(self.robot)
        self.fk = BatchedFK(self.model, self.robot)
        self.body_names = body_names(self.model)
        self.joint_limits = model_joint_limits(self.model, self.robot)  # (J, 2) rad
        exists = self.path.exists()
        if exists and not (append or overwrite):
            raise LibraryError(
                self.path,
                "exists; pass --append/--resume to add clips or --overwrite to replace it",
            )
        self._mode = os.stat(self.path).st_mode & 0o7777 if exists else 0o666 & ~_umask()
        self._existing: MotionLibrary | None = None
        self._rebuild = False
        self.dropped: list[str] = []
        self._names: set[str] = set()
        if exists and append:
            existing = MotionLibrary.open(self.path, fields=())  # validates schema and robot
            if existing.fingerprint != self.robot.fingerprint:
                raise LibraryError(
                    self.path,
                    f"was written for robot {existing.fingerprint}, "
                    f"this robot is {self.robot.fingerprint}; "
                    "libraries of different robots cannot be mixed",
                )
            if abs(existing.fps - self.fps) > 1e-9:
                raise LibraryError(
                    self.path, f"is at {existing.fps} Hz, cannot append clips at {self.fps} Hz"
                )
            damage = find_damage(self.path, existing.clips)
            self.dropped = sorted({c for d in damage for c in d.clips})
            self._existing = existing
            self._rebuild = bool(damage) or not existing.checksummed
            self._names = {c.name for c in existing.clips} - set(self.dropped)

    def notes(self) -> list[str]:
        """What the writer found and did before writing, for the user (one line each)."""
        out = []
        if self.stale_lock is not None:
            out.append(
                f"{self.path}: took over the lock of a writer that died: "
                f"{self.stale_lock.describe()}"
            )
        if self.removed_temp_files:
            out.append(
                f"{self.path}: removed {len(self.removed_temp_files)} temporary file(s) "
                "a killed run left: " + ", ".join(p.name for p in self.removed_temp_files)
            )
        if self.dropped:
            out.append(
                f"{self.path}: damaged clip(s) dropped, to be written again: "
                + ", ".join(self.dropped)
            )
        elif self._rebuild:
            out.append(f"{self.path}: written without checksums; rewriting it with them")
        return out

    # -- file layout -------------------------------------------------------------------------
    def _open_temp(self) -> None:
        """Create the temporary file: a copy of the library being appended to, or a new one."""
        fd, tmp = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent
        )
        os.close(fd)
        self._tmp = Path(tmp)
        os.chmod(self._tmp, self._mode)
        if self._existing is not None and not self._rebuild:
            shutil.copyfile(self.path, self._tmp)
            self._h5 = h5py.File(self._tmp, "r+")
            upgrade_to_v2(self._h5)
            return
        self._h5 = h5py.File(self._tmp, "w")
        self._init_file()
        if self._existing is not None:
            self._copy_good_clips(self._existing)

    def _init_file(self) -> None:
        h = self._h5
        h.attrs.update(
            schema_version=SCHEMA_VERSION,
            fps=self.fps,
            joint_names=json.dumps(list(self.robot.joint_names)),
            body_names=json.dumps(self.body_names),
            robot_name=self.robot.name,
            robot_fingerprint=self.robot.fingerprint,
            writer=f"stubborn {__version__}",
            num_frames=0,
            joint_limits=json.dumps(self.joint_limits.tolist()),
        )
        frames = h.create_group("frames")
        for key, shape in frame_shapes(self.robot.num_joints, len(self.body_names)).items():
            create_dataset(
                frames, key, shape, np.float32, max(1, CHUNK_VALUES // int(np.prod(shape)))
            )
        clips = h.create_group("clips")
        for key, dtype in CLIP_COLUMNS.items():
            create_dataset(clips, key, (), dtype, 256)
        init_support(h)

    def _copy_good_clips(self, existing: MotionLibrary) -> None:
        """Rewrite the existing library's undamaged clips (and its run log) into the new file."""
        with h5py.File(existing.path, "r") as src:
            self._h5.attrs["runs"] = src.attrs.get("runs", "[]")
            for c in existing.clips:
                if c.name in self.dropped:
                    continue
                frames = {k: src[f"frames/{k}"][c.start : c.stop] for k in FRAME_FIELDS}
                frames.update(support_frames(src, c))
                self._append(c, frames, existing.source_keypoint_names)

    # -- adding clips --------------------------------------------------------------------------
    def has_clip(self, name: str) -> bool:
        return name in self._names

    def add(self, traj: RobotTrajectory) -> ClipInfo:
        """Resample `traj` to the library rate, derive all fields and append them as a new clip."""
        if traj.name in self._names:
            raise LibraryError(
                self.path,
                "a clip of this name is already in the library "
                "(use --resume to skip it or --overwrite to rebuild)",
                clip=traj.name,
            )
        try:
            traj.validate(self.robot.num_joints)
        except ValueError as exc:
            raise LibraryError(traj.source_file or self.path, str(exc), clip=traj.name) from None
        frames = library_frames(traj, self.fps, self.fk)
        return self.add_frames(traj, frames)

    def add_frames(self, traj: RobotTrajectory, frames: dict[str, np.ndarray]) -> ClipInfo:
        """Append precomputed library fields (e.g. from another process) as a new clip."""
        if traj.name in self._names:
            raise LibraryError(
                self.path, "a clip of this name is already in the library", clip=traj.name
            )
        n = frames["root_pos"].shape[0]
        info = ClipInfo(
            traj.name,
            str(traj.source_file),
            traj.source_format,
            float(traj.fps),
            0,
            n,
            {k: float(v) for k, v in traj.quality.items()},
            [resample_box(b, traj.fps, self.fps) for b in traj.support_boxes],
            traj.source_range_s,
        )
        problem = check_values(
            frames,
            [info],
            self.fps,
            self.joint_limits,
            list(self.robot.joint_names),
            self.body_names,
            self.checks,
        )
        if problem:
            raise LibraryError(traj.source_file or self.path, problem[1], clip=traj.name)
        if self._h5 is None:
            self._open_temp()
        info = self._append(info, frames, traj.source_keypoint_names)
        self.clips_added += 1
        return info

    def _append(self, info: ClipInfo, frames: dict[str, np.ndarray], keypoint_names=()) -> ClipInfo:
        n = frames["root_pos"].shape[0]
        start = int(self._h5.attrs["num_frames"])
        for key in FRAME_FIELDS:
            ds = self._h5["frames"][key]
            ds.resize(start + n, axis=0)
            ds[start:] = frames[key]
        info = ClipInfo(
            info.name,
            info.source_file,
            info.source_format,
            info.source_fps,
            start,
            n,
            info.quality,
            info.support,
            info.source_range_s,
        )
        clips = self._h5["clips"]
        c = clips["name"].shape[0]
        for key in CLIP_COLUMNS:
            clips[key].resize(c + 1, axis=0)
        row = {**info.__dict__, "quality": json.dumps(info.quality)}
        for key in CLIP_COLUMNS:
            clips[key][c] = row[key]
        write_support(self._h5, frames, start, n, info.support, keypoint_names, info.source_range_s)
        self._h5.attrs["num_frames"] = start + n
        self._names.add(info.name)
        return info

    def record_run(self, command: str, config: dict) -> None:
        """Append this run's resolved configuration to the library's `runs` attribute (a JSON list
        of {command, config, writer, time}) when it commits, so every library says how each of
        its clips was made."""
        self._runs.append(
            {
                "command": command,
                "config": config,
                "writer": f"stubborn {__version__}",
                "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            }
        )

    # -- commit / abort ------------------------------------------------------------------------
    def commit(self) -> None:
        """Rename the temporary file over the target; with no clip added, leave the target as it
        was (nothing is created)."""
        if self._h5 is not None:
            h = self._h5
            runs = json.loads(h.attrs.get("runs", "[]")) + self._runs
            h.attrs["runs"] = json.dumps(runs, default=str)
            h.attrs["writer"] = f"stubborn {__version__}"
            h.attrs["digest"] = digest(read_columns(h))
            h.flush()
            h.close()
            self._h5 = None
            os.replace(self._tmp, self.path)
            self._tmp = None
        self._lock.release()

    def abort(self) -> None:
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)
            self._tmp = None
        lock = getattr(self, "_lock", None)
        if lock is not None:
            lock.release()

    def __enter__(self) -> LibraryWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.commit()
        else:
            self.abort()

    def __del__(self) -> None:  # an abandoned writer never leaves its temp file or lock behind
        with contextlib.suppress(Exception):
            self.abort()


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
