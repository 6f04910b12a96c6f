"""The motion library's file layout (HDF5): versions, the clip table, frame datasets, errors.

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

Added in schema version 2 (a version-1 file reads as all frames flat, no boxes, no skeleton;
:mod:`.support` reads and writes these)::

    /frames/flat_ground      (N,) bool     False where the source stands on something above the
                                           floor (a box not in the data): no episode starts there
    /frames/source_keypoints (N, S, 3) float32 m, world (optional): the scaled source skeleton,
                                           attr names (JSON list, S); NaN for clips without one
    /clips/support           (C,) str      JSON list of support boxes {lo, hi (2,) m, top m,
                                           top_human m, segments [[start, stop] library frames]}
    /clips/source_range_s    (C, 2) float64 s (optional): times of the clip's first and last frame
                                           in its source file (``retarget --start/--end``); NaN
                                           where not known (imported motion)

The bottom of the package: every other module of it imports from here, this one from none of them.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

SCHEMA_VERSION = 2
READABLE_SCHEMAS = (1, 2)  # version 1: no support boxes / flat_ground / source skeleton
DEFAULT_FPS = 50.0
READ_BLOCK = 65536  # frames per read when loading a library
CHUNK_VALUES = 65536  # float32 values per chunk of a frame dataset (256 KiB)
STR = h5py.string_dtype()
CLIP_COLUMNS = {
    "name": STR,
    "source_file": STR,
    "source_format": STR,
    "source_fps": np.float64,
    "start": np.int64,
    "length": np.int64,
    "quality": STR,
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
    support: list = field(default_factory=list)  # support boxes (dicts, see the module docstring)
    source_range_s: tuple[float, float] | None = None  # s within the source file; None: unknown

    @property
    def stop(self) -> int:
        return self.start + self.length


def frame_shapes(num_joints: int, num_bodies: int) -> dict[str, tuple[int, ...]]:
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


def create_dataset(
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


def clip_table(cols: dict[str, list], path: Path, num_frames: int) -> list[ClipInfo]:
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
