"""The frame-indexed motion library (HDF5): schema, writer and reader.

Layout of a library file (schema version 2)::

    /                  attrs: schema_version, fps, joint_names, body_names, robot_name,
                              robot_fingerprint, writer, num_frames, runs (JSON list of the
                              command and resolved configuration of each run that wrote clips),
                              joint_limits (JSON (J, 2) rad, the model's ranges the values were
                              checked against), digest (sha256 of the clip table)
    /frames/<field>    one dataset per FRAME_FIELDS entry, (N, ...) float32, all clips
                       concatenated along axis 0 (global frame index)
    /clips/name        (C,) str      clip name, unique
    /clips/source_file (C,) str
    /clips/source_format (C,) str
    /clips/source_fps  (C,) float64  Hz
    /clips/start       (C,) int64    first global frame
    /clips/length      (C,) int64    frames at the library rate
    /clips/quality     (C,) str      JSON object of per-clip quality metrics

Added in schema version 2 (a version-1 file reads as all frames flat, no boxes, no skeleton)::

    /frames/flat_ground      (N,) bool     False where the source stands on something above the
                                           floor (a box not in the data): no episode starts there
    /frames/source_keypoints (N, S, 3) float32 m, world (optional): the scaled source skeleton,
                                           attr names (JSON list, S); NaN for clips without one
    /clips/support           (C,) str      JSON list of support boxes {lo, hi (2,) m, top m,
                                           top_human m, segments [[start, stop] library frames]}

Integrity: every numeric dataset carries HDF5's per-chunk Fletcher-32 checksum, verified by HDF5
on every read, so a damaged chunk is an error, never wrong numbers. HDF5 cannot filter
variable-length strings, so the clip table is covered by the `digest` attribute instead.
Libraries written before checksums existed (no filter, no digest) still open. What a checksum
cannot vouch for (values written wrong in the first place) is checked on open: see
:class:`ValueChecks`.

Writes are atomic: the writer works on a temporary file next to the target and renames it over
the target when it is committed, so a crash or an interrupted run never leaves a half-written
library, and an existing library stays valid until the rename. One writer at a time holds the
library's lock (:mod:`.lock`); a writer that adds nothing creates nothing.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from .. import __version__
from .lock import LockHeld, WriterLock
from .robot import BatchedFK, RobotConfig, body_names, build_mj_model, load_robot_config
from .trajectory import FRAME_FIELDS, RobotTrajectory, library_frames, resample_box

SCHEMA_VERSION = 2
READABLE_SCHEMAS = (1, 2)  # version 1: no support boxes / flat_ground / source skeleton
DEFAULT_FPS = 50.0
_READ_BLOCK = 65536  # frames per read when loading a library
_CHUNK_VALUES = 65536  # float32 values per chunk of a frame dataset (256 KiB)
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
_DAMAGE_HELP = (
    "copy the library again from a good copy, or re-run the command that wrote these "
    "clips with --resume (retarget) or --append (import-motion): it drops the damaged "
    "clips and writes them again"
)


class LibraryError(ValueError):
    """A motion library is unusable. The message names the file (and clip) and what to do."""

    def __init__(self, path: str | os.PathLike, problem: str, clip: str | None = None):
        where = str(path) + (f", clip {clip!r}" if clip else "")
        super().__init__(f"{where}: {problem}")
        self.path = str(path)
        self.clip = clip


@dataclass(frozen=True)
class ValueChecks:
    """Checks on the values of a library, which a checksum cannot vouch for (it only proves the
    bytes are those written). The writer applies them to every new clip and
    :meth:`MotionLibrary.open` to what it loads, so a library that was written also opens.

    joint_limit_tol: rad a joint may lie outside the model's range (retargeting holds the range;
        the margin admits imported clips that graze it, a corrupt value is far outside).
    quat_norm_tol: allowed | |q| - 1 | of the stored (normalised, float32) quaternions.
    joint_vel_tol: rad/s allowed between joint_vel and the central differences of joint_pos,
        which is how the writer derives it (float32 rounding gives ~1e-5 rad/s at 50 Hz).
    root_vel_tol: m/s allowed between the root body's linear velocity and d(root_pos)/dt.
    """

    joint_limit_tol: float = 0.1
    quat_norm_tol: float = 1e-3
    joint_vel_tol: float = 1e-2
    root_vel_tol: float = 1e-2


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
    support: list = field(default_factory=list)  # support boxes (dicts, see the module docstring)

    @property
    def stop(self) -> int:
        return self.start + self.length


def _frame_shapes(num_joints: int, num_bodies: int) -> dict[str, tuple[int, ...]]:
    J, B = num_joints, num_bodies
    return {
        "root_pos": (3,),
        "root_quat": (4,),
        "joint_pos": (J,),
        "joint_vel": (J,),
        "body_pos_w": (B, 3),
        "body_quat_w": (B, 4),
        "body_lin_vel_w": (B, 3),
        "body_ang_vel_w": (B, 3),
    }


def _create_dataset(
    group: h5py.Group, name: str, row_shape: tuple[int, ...], dtype, rows_per_chunk: int
):
    """An empty, growable dataset; every one the writer creates goes through here so that all get
    the per-chunk checksum (variable-length strings cannot: the digest covers them)."""
    checksum = h5py.check_string_dtype(np.dtype(dtype)) is None
    return group.create_dataset(
        name,
        shape=(0, *row_shape),
        maxshape=(None, *row_shape),
        dtype=dtype,
        chunks=(rows_per_chunk, *row_shape),
        fletcher32=checksum,
    )


def _model_joint_limits(model, robot: RobotConfig) -> np.ndarray:
    """(J, 2) rad position ranges of the robot's joints, in its joint order."""
    return np.array([model.joint(name).range for name in robot.joint_names], dtype=np.float64)


def _digest(clip_columns: dict[str, list]) -> str:
    """sha256 of the clip table (HDF5 cannot checksum its variable-length strings), the support
    boxes of schema 2 included."""
    keys = [*_CLIP_COLUMNS, *(["support"] if "support" in clip_columns else [])]
    doc = [[k, [_plain(v) for v in clip_columns[k]]] for k in keys]
    return hashlib.sha256(json.dumps(doc).encode()).hexdigest()


def _plain(v):
    """An attribute or table value as a plain JSON value (numpy scalars and bytes normalised)."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def _read_columns(h: h5py.File) -> dict[str, list]:
    g = h["clips"]
    out = {}
    for k in _CLIP_COLUMNS:
        try:
            out[k] = (g[k].asstr()[...] if _CLIP_COLUMNS[k] is _STR else g[k][...]).tolist()
        except OSError as exc:
            raise _Damaged([(0, g[k].shape[0] - 1)], str(exc), f"clips/{k}") from None
    if "support" in g:  # schema 2
        out["support"] = g["support"].asstr()[...].tolist()
    return out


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
        self.joint_limits = _model_joint_limits(self.model, self.robot)  # (J, 2) rad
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
            _upgrade_to_v2(self._h5)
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
        for key, shape in _frame_shapes(self.robot.num_joints, len(self.body_names)).items():
            _create_dataset(
                frames, key, shape, np.float32, max(1, _CHUNK_VALUES // int(np.prod(shape)))
            )
        clips = h.create_group("clips")
        for key, dtype in _CLIP_COLUMNS.items():
            _create_dataset(clips, key, (), dtype, 256)
        _init_support(h)

    def _copy_good_clips(self, existing: MotionLibrary) -> None:
        """Rewrite the existing library's undamaged clips (and its run log) into the new file."""
        with h5py.File(existing.path, "r") as src:
            self._h5.attrs["runs"] = src.attrs.get("runs", "[]")
            for c in existing.clips:
                if c.name in self.dropped:
                    continue
                frames = {k: src[f"frames/{k}"][c.start : c.stop] for k in FRAME_FIELDS}
                frames.update(_support_frames(src, c))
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
        )
        clips = self._h5["clips"]
        c = clips["name"].shape[0]
        for key in _CLIP_COLUMNS:
            clips[key].resize(c + 1, axis=0)
        row = {**info.__dict__, "quality": json.dumps(info.quality)}
        for key in _CLIP_COLUMNS:
            clips[key][c] = row[key]
        _write_support(self._h5, frames, start, n, info.support, keypoint_names)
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
            h.attrs["digest"] = _digest(_read_columns(h))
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


# -- damage ----------------------------------------------------------------------------------------
@dataclass
class Damage:
    """Chunks of one dataset whose checksum (or read) failed."""

    dataset: str  # e.g. "frames/joint_pos"
    frames: list[tuple[int, int]]  # global [first, last] rows of each damaged chunk
    clips: list[str]  # clips those rows belong to ([] for the clip table)
    detail: str = ""

    def describe(self, clips: list[ClipInfo] | None = None) -> str:
        if not self.frames:
            return f"{self.dataset} is damaged ({self.detail})"
        what = "rows" if self.dataset.startswith("clips/") else "frames"
        ranges = ", ".join(f"{a}-{b}" for a, b in self.frames[:6]) + (
            " ..." if len(self.frames) > 6 else ""
        )
        text = f"{self.dataset} is damaged (checksum mismatch) in {what} {ranges}"
        if self.clips and clips is not None:
            by_name = {c.name: c for c in clips}
            parts = []
            for name in self.clips[:6]:
                c = by_name[name]
                lo = max(min(a for a, b in self.frames if b >= c.start and a < c.stop), c.start)
                hi = min(max(b for a, b in self.frames if b >= c.start and a < c.stop), c.stop - 1)
                parts.append(f"{name!r} frames {lo - c.start}-{hi - c.start}")
            text += "; clip " + ", ".join(parts) + (" ..." if len(self.clips) > 6 else "")
        elif self.dataset.startswith("clips/"):
            text += " (the clip table)"
        return text


class _Damaged(Exception):
    def __init__(self, rows: list[tuple[int, int]], detail: str, dataset: str = ""):
        self.rows, self.detail, self.dataset = rows, detail, dataset


def _read_rows(ds: h5py.Dataset, lo: int, m: int, buf: np.ndarray) -> None:
    """ds[lo:lo + m] -> buf[:m]; on a read error, find the chunks that fail and raise _Damaged."""
    try:
        ds.read_direct(buf, source_sel=np.s_[lo : lo + m], dest_sel=np.s_[:m])
        return
    except OSError as exc:
        detail = str(exc)
    step = ds.chunks[0] if ds.chunks else m
    bad = []
    for a in range(lo - lo % step, lo + m, step):
        a0, b0 = max(a, lo), min(a + step, lo + m)
        try:
            ds.read_direct(buf, source_sel=np.s_[a0:b0], dest_sel=np.s_[a0 - lo : b0 - lo])
        except OSError:
            bad.append((a, min(a + step, ds.shape[0]) - 1))
    raise _Damaged(bad or [(lo, lo + m - 1)], detail)


def _clips_of(rows: list[tuple[int, int]], clips: list[ClipInfo]) -> list[str]:
    return [c.name for c in clips if any(a < c.stop and b >= c.start for a, b in rows)]


def find_damage(path: str | os.PathLike, clips: list[ClipInfo]) -> list[Damage]:
    """Read every chunk of every dataset of a library and list the damaged ones (HDF5 verifies
    each chunk's checksum on read); also checks the digest of the clip table."""
    path = Path(path)
    found: list[Damage] = []
    with _open_h5(path) as h:
        datasets: list[tuple[str, h5py.Dataset]] = []
        h.visititems(
            lambda name, obj: (
                datasets.append((name, obj)) if isinstance(obj, h5py.Dataset) else None
            )
        )
        for name, ds in datasets:
            if ds.dtype.kind == "O" or ds.shape[0] == 0:
                continue  # strings: covered by the digest
            block = ds.chunks[0] * max(1, _READ_BLOCK // ds.chunks[0]) if ds.chunks else _READ_BLOCK
            buf = np.empty((min(block, ds.shape[0]), *ds.shape[1:]), dtype=ds.dtype)
            rows: list[tuple[int, int]] = []
            detail = ""
            for lo in range(0, ds.shape[0], block):
                try:
                    _read_rows(ds, lo, min(block, ds.shape[0] - lo), buf)
                except _Damaged as d:
                    rows += d.rows
                    detail = d.detail
            if rows:
                found.append(
                    Damage(
                        name,
                        rows,
                        _clips_of(rows, clips) if name.startswith("frames/") else [],
                        detail,
                    )
                )
        if "digest" in h.attrs:
            try:
                columns = _read_columns(h)
            except _Damaged:
                columns = None  # a damaged clip table chunk is reported above
            if columns is not None and _digest(columns) != _plain(h.attrs["digest"]):
                found.append(Damage("clips", [], [], "digest mismatch"))
    return found


@dataclass
class VerifyReport:
    """What :func:`verify_library` found: damaged chunks, and the first value-check failure."""

    path: Path
    clips: list[ClipInfo]
    checksummed: bool
    damage: list[Damage]
    values: str | None  # the first ValueChecks failure, None if the values pass

    @property
    def ok(self) -> bool:
        return not self.damage and self.values is None

    def lines(self) -> list[str]:
        out = [d.describe(self.clips) for d in self.damage]
        if self.damage:
            out.append("to repair: " + _DAMAGE_HELP)
        if self.values:
            out.append(self.values)
        if not self.checksummed:
            out.append(
                "no checksums in this library (written before they were added): damaged chunks "
                "cannot be detected, only the value checks were done"
            )
        size = self.path.stat().st_size / 2**20
        verdict = "OK" if self.ok else "DAMAGED" if self.damage else "values FAILED"
        what = "every chunk read and verified" if self.checksummed else "every chunk read"
        out.append(
            f"{self.path}: {verdict} ({len(self.clips)} clips, {size:,.1f} MiB; {what}, "
            "values checked)"
        )
        return out


def verify_library(path: str | os.PathLike, checks: ValueChecks | None = None) -> VerifyReport:
    """Read every chunk of a library (checksums) and check its values; raises LibraryError only
    when the file cannot be opened at all."""
    path = Path(path)
    header = MotionLibrary.open(path, fields=())
    damage = find_damage(path, header.clips)
    damaged = {d.dataset for d in damage}
    if "clips" in damaged or any(d.startswith("clips/") for d in damaged):
        return VerifyReport(path, header.clips, header.checksummed, damage, None)
    fields = [f for f in FRAME_FIELDS if f"frames/{f}" not in damaged]
    try:
        MotionLibrary.open(path, fields=fields, checks=checks)
        values = None
    except LibraryError as exc:
        values = str(exc)
    return VerifyReport(path, header.clips, header.checksummed, damage, values)


# -- opening ---------------------------------------------------------------------------------------
def _check_path(path: Path) -> None:
    """Refuse, with one clear message, a path that cannot hold a library."""
    if path.is_dir():
        inside = sorted(p.name for p in path.glob("*.h5"))[:5]
        raise LibraryError(
            path,
            "is a directory, not a motion library file"
            + (f"; it holds {', '.join(inside)}" if inside else ""),
        )
    if not path.exists():
        raise LibraryError(path, "no such file")
    if not os.access(path, os.R_OK):
        raise LibraryError(path, "cannot be read (permission denied); check its owner and mode")
    size = path.stat().st_size
    if size == 0:
        raise LibraryError(
            path, "is empty (0 bytes): an interrupted copy or write? Copy it again or rebuild it"
        )
    if not h5py.is_hdf5(path):
        raise LibraryError(
            path,
            "is not an HDF5 file (a Stubborn motion library is written by `stubborn retarget` "
            "or `stubborn import-motion`)",
        )


def _open_h5(path: Path) -> h5py.File:
    """h5py.File(path, "r") with HDF5's errors turned into LibraryError."""
    _check_path(path)
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise LibraryError(path, _explain_open_error(path, exc)) from None


def _explain_open_error(path: Path, exc: OSError) -> str:
    msg = str(exc)
    m = re.search(r"truncated file: eof = (\d+).*stored_eof = (\d+)", msg)
    if m:
        have, want = int(m.group(1)), int(m.group(2))
        return (
            f"is truncated: {have:,} of its {want:,} bytes are there "
            "(an interrupted copy or write?); "
            "copy it again"
        )
    if "unable to lock file" in msg:
        return (
            "is open for writing in another program (HDF5 file lock); "
            "wait for it to finish or close it "
            "(on a filesystem without working locks, set HDF5_USE_FILE_LOCKING=FALSE)"
        )
    return f"cannot be read by HDF5 ({msg}); the file is damaged: copy it again or rebuild it"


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
        self.checksummed = True  # every frame dataset carries a per-chunk checksum
        self.flat_ground = np.ones(self.num_frames, dtype=bool)  # (N,) start frames allowed
        self.source_keypoint_names: list[str] = []  # empty: no source skeleton stored
        self.verified = False  # the loaded values passed ValueChecks

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps

    def clip(self, name: str) -> ClipInfo:
        for c in self.clips:
            if c.name == name:
                return c
        raise LibraryError(
            self.path,
            f"no clip named {name!r}; the library has: "
            + ", ".join(c.name for c in self.clips[:20])
            + (" ..." if len(self.clips) > 20 else ""),
        )

    def _as_backend(self, x: np.ndarray):
        if self.device is None:
            return x
        import torch

        return torch.as_tensor(x, device=self.device)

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
        verify: bool = True,
        checks: ValueChecks | None = None,
    ) -> MotionLibrary:
        """Open and validate a library.

        fields: which FRAME_FIELDS to load (default all; () loads only the clip table).
        bodies: subset of body names for the body_* fields (default all, in file order).
        device: None for numpy arrays, or a torch device ("cpu", "cuda") for torch tensors.
        expected_fingerprint: refuse a library written for another robot.
        verify: apply :class:`ValueChecks` (``checks``) to the loaded fields (joint limits, unit
            quaternions, velocities consistent with positions); False skips them for speed.
            Checksums and the digest are always verified.

        Every problem raises :class:`LibraryError` naming the file, and the clip and frame where
        there is one: a missing, empty, truncated, locked, non-HDF5 or damaged file, a directory.
        """
        path = Path(path)
        fields = FRAME_FIELDS if fields is None else tuple(fields)
        for f in fields:
            if f not in FRAME_FIELDS:
                raise LibraryError(
                    path, f"unknown field {f!r}; fields are {', '.join(FRAME_FIELDS)}"
                )
        with _open_h5(path) as h:
            try:
                return cls._read(
                    h,
                    path,
                    fields,
                    bodies,
                    device,
                    expected_fingerprint,
                    check_finite,
                    (checks or ValueChecks()) if verify else None,
                )
            except _Damaged as d:  # only from the clip table: frame damage is reported in _read
                raise LibraryError(
                    path,
                    Damage(d.dataset, d.rows, [], d.detail).describe()
                    + "; copy the library again from a good copy",
                ) from None
            except (OSError, RuntimeError) as exc:  # damaged metadata
                raise LibraryError(
                    path, f"is damaged ({exc}); copy it again or rebuild it"
                ) from None

    @classmethod
    def _read(cls, h, path, fields, bodies, device, expected_fingerprint, check_finite, checks):
        attrs = dict(h.attrs)
        for key in (
            "schema_version",
            "fps",
            "joint_names",
            "body_names",
            "robot_fingerprint",
            "num_frames",
        ):
            if key not in attrs:
                raise LibraryError(
                    path, f"missing attribute {key!r}: not a Stubborn motion library"
                )
        attrs.setdefault("robot_name", "")
        attrs.setdefault("writer", "")
        if int(attrs["schema_version"]) not in READABLE_SCHEMAS:
            raise LibraryError(
                path,
                f"schema version {attrs['schema_version']}, this Stubborn reads "
                f"versions {READABLE_SCHEMAS}; rebuild the library with this version",
            )
        if expected_fingerprint and attrs["robot_fingerprint"] != expected_fingerprint:
            raise LibraryError(
                path,
                f"was written for robot {attrs['robot_fingerprint']}, expected "
                f"{expected_fingerprint}",
            )
        n = int(attrs["num_frames"])
        joint_names = json.loads(attrs["joint_names"])
        all_bodies = json.loads(attrs["body_names"])
        shapes = _frame_shapes(len(joint_names), len(all_bodies))
        for key in FRAME_FIELDS:
            if f"frames/{key}" not in h:
                raise LibraryError(path, f"missing dataset frames/{key}")
            ds = h[f"frames/{key}"]
            if ds.shape != (n, *shapes[key]):
                raise LibraryError(
                    path, f"dataset frames/{key} has shape {ds.shape}, expected {(n, *shapes[key])}"
                )
        for key in _CLIP_COLUMNS:
            if f"clips/{key}" not in h:
                raise LibraryError(path, f"missing dataset clips/{key}")
        columns = _read_columns(h)
        clips = _clip_table(columns, path, n)
        flat_ground, keypoint_names = _read_support(h, path, n, clips)
        if "digest" in attrs and _digest(columns) != _plain(attrs["digest"]):
            raise LibraryError(
                path,
                "the clip table is damaged (digest mismatch); copy the library again "
                "from a good copy",
            )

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
                try:
                    _read_rows(ds, lo, m, buf)
                except _Damaged as d:
                    raise LibraryError(
                        path,
                        Damage(f"frames/{key}", d.rows, _clips_of(d.rows, clips)).describe(clips)
                        + "; "
                        + _DAMAGE_HELP,
                    ) from None
                data = buf[:m]
                if key.startswith("body_") and bodies is not None:
                    data = data[:, body_idx]
                data = data.reshape(data.shape[0], -1)
                if check_finite and not np.isfinite(data.sum(axis=1, dtype=np.float64)).all():
                    _raise_not_finite(path, key, data, lo, clips)
                packed[lo : lo + data.shape[0], cols] = data
        checksummed = all(h[f"frames/{k}"].fletcher32 for k in FRAME_FIELDS)
        verified = False
        if checks is not None and fields:
            views = {k: packed[:, c].reshape(n, *s) for k, (c, s) in layout.items()}
            limits = _library_joint_limits(attrs, len(joint_names))
            problem = check_values(
                views,
                clips,
                float(attrs["fps"]),
                limits,
                joint_names,
                [all_bodies[i] for i in body_idx],
                checks,
                root_body=all_bodies[0],
            )
            if problem:
                raise LibraryError(
                    path,
                    problem[1] + "; the clip was written wrong or the file was changed: "
                    "re-create this clip (or pass --no-verify to skip value checks)",
                    clip=problem[0],
                )
            verified = True
        if device is not None:
            import torch

            packed = torch.from_numpy(packed).to(device)
        lib = cls(path, attrs, clips, packed, layout, device)
        lib.body_names = [all_bodies[i] for i in body_idx]
        lib.checksummed = checksummed
        lib.verified = verified
        lib.flat_ground, lib.source_keypoint_names = flat_ground, keypoint_names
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

    def source_keypoints(self, name: str) -> np.ndarray | None:
        """(L, S, 3) m world scaled source skeleton of a clip (names: source_keypoint_names), read
        from the file on demand; None if the library stores none or the clip has none (NaN)."""
        if not self.source_keypoint_names:
            return None
        c = self.clip(name)
        with h5py.File(self.path, "r") as h:
            kp = h["frames/source_keypoints"][c.start : c.stop]
        return None if np.isnan(kp).all() else kp

    def clip_fields(self, name: str) -> dict:
        c = self.clip(name)
        return self.gather(
            np.arange(c.start, c.stop)
            if self.device is None
            else self._as_backend(np.arange(c.start, c.stop))
        )


# -- value checks ----------------------------------------------------------------------------------
def _library_joint_limits(attrs: dict, num_joints: int) -> np.ndarray | None:
    """(J, 2) rad: the ranges stored with the library, or for one written before they were stored,
    the bundled robot's if it is the library's robot; None (no limit check) otherwise."""
    if "joint_limits" in attrs:
        lim = np.asarray(json.loads(attrs["joint_limits"]), dtype=np.float64)
        return lim if lim.shape == (num_joints, 2) else None
    robot = load_robot_config()
    if str(attrs["robot_fingerprint"]) != robot.fingerprint:
        return None
    return _model_joint_limits(build_mj_model(robot), robot)


def check_values(
    fields: dict[str, np.ndarray],
    clips: list[ClipInfo],
    fps: float,
    joint_limits: np.ndarray | None,
    joint_names: list[str],
    body_names: list[str],
    checks: ValueChecks,
    root_body: str | None = None,
) -> tuple[str, str] | None:
    """The first value that fails :class:`ValueChecks` in frames laid out as in a library (global
    frame index, ``clips`` in order): (clip name, message naming field, frame and values), or None.

    Checks what is present: joint_pos within ``joint_limits`` (J, 2) rad + tol; root_quat and
    body_quat_w of unit norm; joint_vel equal to the central differences of joint_pos (one-sided
    at clip ends, as the writer derives them); the root body's body_lin_vel_w (if ``root_body``,
    default the first of ``body_names``, is loaded) equal to those of root_pos.
    """
    n = next(iter(fields.values())).shape[0] if fields else 0
    if n == 0:
        return None
    dt = 1.0 / fps
    starts = np.repeat([c.start for c in clips], [c.length for c in clips])
    stops = np.repeat([c.stop for c in clips], [c.length for c in clips])
    root_body = body_names[0] if root_body is None and body_names else root_body
    root = body_names.index(root_body) if root_body in body_names else None
    if joint_limits is not None:
        low = (joint_limits[:, 0] - checks.joint_limit_tol).astype(np.float32)
        high = (joint_limits[:, 1] + checks.joint_limit_tol).astype(np.float32)
    lo_n2, hi_n2 = (1 - checks.quat_norm_tol) ** 2, (1 + checks.quat_norm_tol) ** 2
    for lo in range(0, n, _READ_BLOCK):
        hi = min(n, lo + _READ_BLOCK)
        t = np.arange(lo, hi)
        prev, nxt = np.maximum(t - 1, starts[lo:hi]), np.minimum(t + 1, stops[lo:hi] - 1)
        span = ((nxt - prev) * dt).astype(np.float32)
        span = np.where(
            span > 0, span, np.float32(np.inf)
        )  # a one-frame clip: derivative 0, as the writer's
        bad: list[
            tuple[int, int, str]
        ] = []  # (rank, global frame, message) of each check's first failure
        if "joint_pos" in fields and joint_limits is not None:
            q = fields["joint_pos"][lo:hi]
            over = (q < low) | (q > high)  # (T, J)
            if over.any():
                f, j = np.argwhere(over)[0]
                bad.append(
                    (
                        0,
                        lo + f,
                        f"joint_pos of {joint_names[j]} is {q[f, j]:.4g} rad at frame {{}}, "
                        f"outside its range [{joint_limits[j, 0]:.3f}, "
                        f"{joint_limits[j, 1]:.3f}] rad by "
                        f"more than {checks.joint_limit_tol:g} rad",
                    )
                )
        for key in ("root_quat", "body_quat_w"):
            if key not in fields:
                continue
            x = fields[key][lo:hi]
            norm2 = np.einsum(
                "...i,...i->...", x, x
            )  # |q|^2, float32 (exact enough for the tolerance)
            off = (norm2 < lo_n2) | (norm2 > hi_n2)
            if off.any():
                idx = np.argwhere(off)[0]
                norm = np.sqrt(norm2)
                body = f" (body {body_names[idx[1]]})" if key == "body_quat_w" else ""
                bad.append(
                    (
                        0,
                        lo + idx[0],
                        f"{key}{body} has norm {norm[tuple(idx)]:.4g} at frame {{}}; "
                        "quaternions must be of unit length",
                    )
                )
        pairs = [("joint_pos", "joint_vel", None, checks.joint_vel_tol, "rad/s")]
        if root is not None:
            pairs.append(("root_pos", "body_lin_vel_w", root, checks.root_vel_tol, "m/s"))
        for pos_key, vel_key, body, tol, unit in pairs:
            if pos_key not in fields or vel_key not in fields:
                continue
            pos = fields[pos_key]
            fd = (pos[nxt] - pos[prev]) / span[
                :, None
            ]  # float32: ~1e-4 m/s at 100 m from the origin
            vel = fields[vel_key][lo:hi] if body is None else fields[vel_key][lo:hi, body]
            err = np.abs(vel - fd) > tol
            if err.any():
                f, j = np.argwhere(err)[0]
                what = (
                    f"joint_vel of {joint_names[j]}"
                    if body is None
                    else f"body_lin_vel_w of {root_body}"
                )
                bad.append(
                    (
                        1,
                        lo + f,
                        f"{what} is {vel[f, j]:.4g} {unit} at frame {{}}, but the positions at the "
                        f"library's rate ({fps} Hz) give {fd[f, j]:.4g} {unit}",
                    )
                )
        if bad:
            # Values out of range before inconsistent velocities: a wrong position also makes the
            # velocities of its neighbours disagree, but the position is the one to name.
            _, frame, message = min(bad)
            clip = next(c for c in clips if c.start <= frame < c.stop)
            local = frame - clip.start
            return clip.name, message.format(
                f"{local}" + (f" (global frame {frame})" if local != frame else "")
            )
    return None


def _raise_not_finite(
    path: Path, key: str, data: np.ndarray, first: int, clips: list[ClipInfo]
) -> None:
    # A row sum is non-finite iff a value in it is NaN/Inf (finite float32 sums cannot overflow
    # float64), so the cheap check above only falls through to this exact search on failure.
    frame = first + int(np.argmax(~np.isfinite(data).all(axis=1)))
    clip = next((c for c in clips if c.start <= frame < c.stop), None)
    local = frame - clip.start if clip else frame
    raise LibraryError(
        path,
        f"{key} is NaN or Inf at frame {local} (global frame {frame}); re-create this clip",
        clip=clip.name if clip else None,
    )


def _clip_table(cols: dict[str, list], path: Path, num_frames: int) -> list[ClipInfo]:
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
            raise LibraryError(
                path,
                f"clip starts at frame {start}, expected {expect}: clip table corrupt",
                clip=name,
            )
        expect = start + length
        try:
            quality = json.loads(cols["quality"][i] or "{}")
        except ValueError:
            raise LibraryError(
                path, "quality column is not JSON: clip table corrupt", clip=name
            ) from None
        clips.append(
            ClipInfo(
                name,
                str(cols["source_file"][i]),
                str(cols["source_format"][i]),
                float(cols["source_fps"][i]),
                start,
                length,
                quality,
            )
        )
    if expect != num_frames:
        raise LibraryError(path, f"clip table covers {expect} frames, the file has {num_frames}")
    return clips


# -- schema 2: support above the floor and the source skeleton (see the module docstring) -------
def _init_support(h: h5py.File) -> None:
    _create_dataset(h["frames"], "flat_ground", (), bool, _CHUNK_VALUES)
    _create_dataset(h["clips"], "support", (), _STR, 256)


def _upgrade_to_v2(h: h5py.File) -> None:
    """Appending to a version-1 file: every existing frame is flat ground, no clip has boxes."""
    if int(h.attrs["schema_version"]) >= 2:
        return
    n, c = int(h.attrs["num_frames"]), h["clips/name"].shape[0]
    _init_support(h)
    h["frames/flat_ground"].resize(n, axis=0)
    h["frames/flat_ground"][:] = True
    h["clips/support"].resize(c, axis=0)
    h["clips/support"][:] = "[]"
    h.attrs["schema_version"] = SCHEMA_VERSION


def _support_frames(src: h5py.File, c: ClipInfo) -> dict[str, np.ndarray]:
    """A clip's flat_ground and source skeleton rows from a library being rewritten."""
    out = {}
    for key in ("flat_ground", "source_keypoints"):
        if f"frames/{key}" in src:
            out[key] = src[f"frames/{key}"][c.start : c.stop]
    return out


def _write_support(
    h: h5py.File, frames: dict, start: int, n: int, boxes: list, keypoint_names
) -> None:
    """Append a clip's flat_ground (all True if absent), source skeleton (NaN if absent) and
    support boxes."""
    flat = frames.get("flat_ground")
    ds = h["frames/flat_ground"]
    ds.resize(start + n, axis=0)
    ds[start:] = True if flat is None else flat
    kp = frames.get("source_keypoints")
    if kp is not None and "source_keypoints" not in h["frames"]:
        # the first clip with a skeleton fixes the names; earlier clips get NaN
        S = kp.shape[1]
        ds = _create_dataset(
            h["frames"], "source_keypoints", (S, 3), np.float32, max(1, _CHUNK_VALUES // (3 * S))
        )
        ds.attrs["names"] = json.dumps(list(keypoint_names))
        ds.resize(start, axis=0)
        ds[:] = np.nan
    if "source_keypoints" in h["frames"]:
        ds = h["frames/source_keypoints"]
        names = json.loads(ds.attrs["names"])
        ds.resize(start + n, axis=0)
        rows = np.full((n, len(names), 3), np.nan, dtype=np.float32)
        if kp is not None:
            have = list(keypoint_names)
            for i, name in enumerate(names):
                if name in have:
                    rows[:, i] = kp[:, have.index(name)]
        ds[start:] = rows
    col = h["clips/support"]
    col.resize(col.shape[0] + 1, axis=0)
    col[-1] = json.dumps(boxes)


def _read_support(
    h: h5py.File, path: Path, n: int, clips: list[ClipInfo]
) -> tuple[np.ndarray, list[str]]:
    """flat_ground (N,) bool (all True in a version-1 file) and the source keypoint names ([] if
    none); sets each clip's support boxes on `clips`."""
    if int(h.attrs["schema_version"]) < 2:
        return np.ones(n, dtype=bool), []
    for key in ("frames/flat_ground", "clips/support"):
        if key not in h:
            raise LibraryError(path, f"missing dataset {key} (schema version 2)")
    flat = h["frames/flat_ground"][...].astype(bool)
    if flat.shape != (n,):
        raise LibraryError(
            path, f"dataset frames/flat_ground has shape {flat.shape}, expected {(n,)}"
        )
    support = h["clips/support"].asstr()[...]
    if len(support) != len(clips):
        raise LibraryError(path, "clips/support has a different length than the clip table")
    for c, s in zip(clips, support):
        c.support = json.loads(s or "[]")
    names = []
    if "frames/source_keypoints" in h:
        ds = h["frames/source_keypoints"]
        names = json.loads(ds.attrs["names"])
        if ds.shape != (n, len(names), 3):
            raise LibraryError(
                path,
                f"dataset frames/source_keypoints has shape {ds.shape}, "
                f"expected {(n, len(names), 3)}",
            )
    return flat, names
