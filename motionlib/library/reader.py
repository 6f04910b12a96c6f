"""The reader: a whole library validated and loaded into one packed array for batched gathers."""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from ..trajectory import FRAME_FIELDS
from .checks import ValueChecks, check_values, library_joint_limits, raise_not_finite
from .integrity import (
    DAMAGE_HELP,
    Damage,
    Damaged,
    clips_of,
    digest,
    open_h5,
    plain,
    read_columns,
    read_rows,
)
from .schema import (
    CLIP_COLUMNS,
    READ_BLOCK,
    READABLE_SCHEMAS,
    ClipInfo,
    LibraryError,
    clip_table,
    frame_shapes,
)
from .support import read_support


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
        with open_h5(path) as h:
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
            except Damaged as d:  # only from the clip table: frame damage is reported in _read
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
        shapes = frame_shapes(len(joint_names), len(all_bodies))
        for key in FRAME_FIELDS:
            if f"frames/{key}" not in h:
                raise LibraryError(path, f"missing dataset frames/{key}")
            ds = h[f"frames/{key}"]
            if ds.shape != (n, *shapes[key]):
                raise LibraryError(
                    path, f"dataset frames/{key} has shape {ds.shape}, expected {(n, *shapes[key])}"
                )
        for key in CLIP_COLUMNS:
            if f"clips/{key}" not in h:
                raise LibraryError(path, f"missing dataset clips/{key}")
        columns = read_columns(h)
        clips = clip_table(columns, path, n)
        flat_ground, keypoint_names = read_support(h, path, n, clips)
        if "digest" in attrs and digest(columns) != plain(attrs["digest"]):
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
            block = ds.chunks[0] * max(1, READ_BLOCK // ds.chunks[0]) if ds.chunks else READ_BLOCK
            # One reused buffer per field: fresh arrays per block would page-fault the data twice.
            buf = np.empty((min(block, n), *ds.shape[1:]), dtype=np.float32)
            for lo in range(0, n, block):
                m = min(block, n - lo)
                try:
                    read_rows(ds, lo, m, buf)
                except Damaged as d:
                    raise LibraryError(
                        path,
                        Damage(f"frames/{key}", d.rows, clips_of(d.rows, clips)).describe(clips)
                        + "; "
                        + DAMAGE_HELP,
                    ) from None
                data = buf[:m]
                if key.startswith("body_") and bodies is not None:
                    data = data[:, body_idx]
                data = data.reshape(data.shape[0], -1)
                if check_finite and not np.isfinite(data.sum(axis=1, dtype=np.float64)).all():
                    raise_not_finite(path, key, data, lo, clips)
                packed[lo : lo + data.shape[0], cols] = data
        checksummed = all(h[f"frames/{k}"].fletcher32 for k in FRAME_FIELDS)
        verified = False
        if checks is not None and fields:
            views = {k: packed[:, c].reshape(n, *s) for k, (c, s) in layout.items()}
            limits = library_joint_limits(attrs, len(joint_names))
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
