"""The writer: clips resampled, derived, checked and added to a library, atomically.

Writes are atomic: the writer works on a temporary file next to the target and renames it over
the target when it is committed, so a crash or an interrupted run never leaves a half-written
library, and an existing library stays valid until the rename. One writer at a time holds the
library's lock (:mod:`..lock`); a writer that adds nothing creates nothing.

A write the machine refuses (disk full, quota, I/O error) aborts: the temporary file and the lock
are removed, the library stays as it was, and the caller gets one :class:`~..files.WriteError`
naming the file and the space needed. Free space is checked before each clip (the bytes its
chunks take) and before the copy an append makes of the library, so a full disk is usually
refused before anything is written. HDF5 must never be left with a file whose close failed: h5py
then crashes the interpreter (a segfault) when it closes the file again at exit, so an aborted
temporary file is closed with its descriptor pointed at /dev/null (:meth:`LibraryWriter.abort`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from ... import __version__
from ..files import fmt_bytes, fsync_file, require_space, umask, write_error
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

# Room for what a clip adds besides its frame chunks (clip table rows, attributes, B-tree nodes).
_METADATA_BYTES = 64 * 1024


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
        self._vfd: int | None = None  # HDF5's descriptor of the temporary file (abort)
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
        self._mode = os.stat(self.path).st_mode & 0o7777 if exists else 0o666 & ~umask()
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

    # -- free space --------------------------------------------------------------------------
    def check_space(self) -> None:
        """Refuse now, before any work, an append whose temporary copy of the library cannot fit
        next to it (every append rewrites the library into a second file; the clips it adds need
        room on top): abort and raise :class:`~..files.WriteError`."""
        if self._existing is not None and self._h5 is None:
            size = os.path.getsize(self.path)
            with self._writing():  # refused: the writer aborts (the lock is released)
                require_space(
                    self.path,
                    size + _METADATA_BYTES,
                    f"the copy of the library ({fmt_bytes(size)}) that adding clips writes next to "
                    "it before it replaces it (and the new clips on top)",
                )

    def _clip_bytes(self, frames: dict[str, np.ndarray]) -> int:
        """Bytes appending ``frames`` adds to the temporary file: the new chunks of every frame
        dataset (HDF5 allocates whole chunks), plus room for metadata."""
        start, n = int(self._h5.attrs["num_frames"]), frames["root_pos"].shape[0]
        group = self._h5["frames"]
        shapes = {k: (ds.shape[1:], ds.dtype.itemsize, ds.chunks[0]) for k, ds in group.items()}
        if "source_keypoints" in frames and "source_keypoints" not in group:  # created now
            row = frames["source_keypoints"].shape[1:]
            shapes["source_keypoints"] = (row, 4, max(1, CHUNK_VALUES // math.prod(row)))
            start_chunks = {"source_keypoints": 0}
        else:
            start_chunks = {}
        total = _METADATA_BYTES
        for key, (row, itemsize, rows) in shapes.items():
            old = start_chunks.get(key, math.ceil(start / rows))
            total += (math.ceil((start + n) / rows) - old) * rows * math.prod(row) * itemsize
        return total

    @contextlib.contextmanager
    def _writing(self, needed: int | None = None):
        """Abort on a write the OS refuses and raise it as one WriteError (h5py raises OSError or,
        for some failed writes, RuntimeError)."""
        try:
            yield
        except (OSError, RuntimeError) as exc:
            error = write_error(self.path, exc, needed)
            self.abort()
            raise error from None

    # -- file layout -------------------------------------------------------------------------
    def _open_temp(self) -> None:
        """Create the temporary file: a copy of the library being appended to, or a new one."""
        self.check_space()
        fd, tmp = tempfile.mkstemp(
            prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent
        )
        os.close(fd)
        self._tmp = Path(tmp)
        os.chmod(self._tmp, self._mode)
        copy = self._existing is not None and not self._rebuild
        if copy:
            shutil.copyfile(self.path, self._tmp)
        # No chunk cache: a write the disk refuses fails in the call that makes it (a cache would
        # write it later, when h5py drops a dataset object, where the error is only printed).
        self._h5 = h5py.File(self._tmp, "r+" if copy else "w", rdcc_nbytes=0)
        self._vfd = self._h5.id.get_vfd_handle()
        if copy:
            upgrade_to_v2(self._h5)
            return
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
            float(traj.source_fps or traj.fps),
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
        with self._writing():
            if self._h5 is None:
                self._open_temp()
        needed = self._clip_bytes(frames)
        start, count = int(self._h5.attrs["num_frames"]), self._h5["clips/name"].shape[0]
        with self._writing(needed):
            require_space(self.path, needed, f"clip {traj.name!r}")
            try:
                info = self._append(info, frames, traj.source_keypoint_names)
                self._h5.flush()  # a failure shows here, at the clip that caused it
            except KeyboardInterrupt:  # Ctrl-C or SIGTERM mid-clip: commit the clips before it
                self._truncate(start, count, traj.name)
                raise
        self.clips_added += 1
        return info

    def _truncate(self, frames: int, clips: int, name: str) -> None:
        """Drop a half-appended clip: every dataset back to ``frames`` frames, ``clips`` clips."""
        for ds in self._h5["frames"].values():
            ds.resize(frames, axis=0)
        for ds in self._h5["clips"].values():
            ds.resize(clips, axis=0)
        self._h5.attrs["num_frames"] = frames
        self._names.discard(name)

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
        """Rename the temporary file over the target; with no clip added (or an interrupted
        set-up: the copy of the library), leave the target as it was (nothing is created)."""
        if self.clips_added == 0:
            self.abort()
            return
        if self._h5 is not None:
            h = self._h5
            with self._writing():
                runs = json.loads(h.attrs.get("runs", "[]")) + self._runs
                h.attrs["runs"] = json.dumps(runs, default=str)
                h.attrs["writer"] = f"stubborn {__version__}"
                h.attrs["digest"] = digest(read_columns(h))
                h.flush()  # may fail (disk full) with the file still open: abort can discard it
            h.close()  # writes nothing more after a flush, even on a full disk
            self._h5 = None
            with self._writing():
                fsync_file(self._tmp)
                os.replace(self._tmp, self.path)
            self._tmp = None
        self._lock.release()

    def abort(self) -> None:
        """Drop the temporary file and release the lock; the library stays as it was."""
        if self._h5 is not None:
            # Close without writing: what HDF5 still holds goes to /dev/null (after a failed
            # write a normal close fails too, and h5py then segfaults closing it again at exit).
            null = os.open(os.devnull, os.O_RDWR)
            with contextlib.suppress(OSError, TypeError):
                os.dup2(null, self._vfd)
            os.close(null)
            with contextlib.suppress(Exception):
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
