"""Schema version 2: support above the floor and the source skeleton (see :mod:`.schema`).

The per-frame `flat_ground` flags, the optional source skeleton, the per-clip support boxes and
the optional source time range:
created with a new file, added to a version-1 file being appended to, written per clip, read and
checked on open.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from .schema import CHUNK_VALUES, SCHEMA_VERSION, STR, ClipInfo, LibraryError, create_dataset


def init_support(h: h5py.File) -> None:
    create_dataset(h["frames"], "flat_ground", (), bool, CHUNK_VALUES)
    create_dataset(h["clips"], "support", (), STR, 256)


def upgrade_to_v2(h: h5py.File) -> None:
    """Appending to a version-1 file: every existing frame is flat ground, no clip has boxes."""
    if int(h.attrs["schema_version"]) >= 2:
        return
    n, c = int(h.attrs["num_frames"]), h["clips/name"].shape[0]
    init_support(h)
    h["frames/flat_ground"].resize(n, axis=0)
    h["frames/flat_ground"][:] = True
    h["clips/support"].resize(c, axis=0)
    h["clips/support"][:] = "[]"
    h.attrs["schema_version"] = SCHEMA_VERSION


def support_frames(src: h5py.File, c: ClipInfo) -> dict[str, np.ndarray]:
    """A clip's flat_ground and source skeleton rows from a library being rewritten."""
    out = {}
    for key in ("flat_ground", "source_keypoints"):
        if f"frames/{key}" in src:
            out[key] = src[f"frames/{key}"][c.start : c.stop]
    return out


def write_support(
    h: h5py.File,
    frames: dict,
    start: int,
    n: int,
    boxes: list,
    keypoint_names,
    source_range_s: tuple[float, float] | None = None,
) -> None:
    """Append a clip's flat_ground (all True if absent), source skeleton (NaN if absent), support
    boxes and source time range (NaN if not known)."""
    flat = frames.get("flat_ground")
    ds = h["frames/flat_ground"]
    ds.resize(start + n, axis=0)
    ds[start:] = True if flat is None else flat
    kp = frames.get("source_keypoints")
    if kp is not None and "source_keypoints" not in h["frames"]:
        # the first clip with a skeleton fixes the names; earlier clips get NaN
        S = kp.shape[1]
        ds = create_dataset(
            h["frames"], "source_keypoints", (S, 3), np.float32, max(1, CHUNK_VALUES // (3 * S))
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
    c = col.shape[0] - 1
    if source_range_s is not None and "source_range_s" not in h["clips"]:
        create_dataset(h["clips"], "source_range_s", (2,), np.float64, 256).resize(c, axis=0)
        h["clips/source_range_s"][:] = np.nan  # clips written before the first known range
    if "source_range_s" in h["clips"]:
        ds = h["clips/source_range_s"]
        ds.resize(c + 1, axis=0)
        ds[c] = (np.nan, np.nan) if source_range_s is None else source_range_s


def read_support(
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
    if "clips/source_range_s" in h:
        ranges = h["clips/source_range_s"][...]
        if ranges.shape != (len(clips), 2):
            raise LibraryError(
                path, f"clips/source_range_s has shape {ranges.shape}, expected {(len(clips), 2)}"
            )
        for c, r in zip(clips, ranges):
            c.source_range_s = (float(r[0]), float(r[1])) if np.isfinite(r).all() else None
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


def solid_boxes(boxes: list[dict], margin: float) -> tuple[np.ndarray, np.ndarray]:
    """World corners lo, hi (n, 3) m of a clip's support boxes as solids standing on the floor.

    A stored box (``clips/support``: footprint lo, hi (2,) m, top m) has its footprint padded by
    the retargeter's footprint margin around the foot points that touched it; the solid is the
    footprint less ``margin`` (never below its midpoint), from z = 0 to the top: the body the
    retargeter kept the robot's geoms out of, and what physics and rendering place.
    """
    lo = np.zeros((len(boxes), 3))
    hi = np.zeros((len(boxes), 3))
    for i, box in enumerate(boxes):
        a, b = np.asarray(box["lo"], float), np.asarray(box["hi"], float)
        mid = 0.5 * (a + b)
        lo[i, :2], hi[i, :2] = np.minimum(a + margin, mid), np.maximum(b - margin, mid)
        hi[i, 2] = float(box["top"])
    return lo, hi
