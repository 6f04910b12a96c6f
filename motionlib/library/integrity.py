"""Integrity: checksums, the clip table's digest, damaged chunks, and files that cannot be opened.

Every numeric dataset carries HDF5's per-chunk Fletcher-32 checksum, verified by HDF5 on every
read, so a damaged chunk is an error, never wrong numbers. HDF5 cannot filter variable-length
strings, so the clip table is covered by the `digest` attribute instead. Libraries written before
checksums existed (no filter, no digest) still open. A damaged read is located to its chunks and
named by dataset, frames and clip (:class:`Damage`); a file that cannot be opened at all (missing,
empty, truncated, locked, not HDF5, a directory) gets one message saying what to do.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from .schema import CLIP_COLUMNS, READ_BLOCK, STR, ClipInfo, LibraryError

DAMAGE_HELP = (
    "copy the library again from a good copy, or re-run the command that wrote these "
    "clips with --resume (retarget) or --append (import-motion): it drops the damaged "
    "clips and writes them again"
)


def digest(clip_columns: dict[str, list]) -> str:
    """sha256 of the clip table (HDF5 cannot checksum its variable-length strings), the support
    boxes of schema 2 included."""
    keys = [*CLIP_COLUMNS, *(["support"] if "support" in clip_columns else [])]
    doc = [[k, [plain(v) for v in clip_columns[k]]] for k in keys]
    return hashlib.sha256(json.dumps(doc).encode()).hexdigest()


def plain(v):
    """An attribute or table value as a plain JSON value (numpy scalars and bytes normalised)."""
    if isinstance(v, bytes):
        return v.decode()
    if isinstance(v, np.generic):
        return v.item()
    return v


def read_columns(h: h5py.File) -> dict[str, list]:
    g = h["clips"]
    out = {}
    for k in CLIP_COLUMNS:
        try:
            out[k] = (g[k].asstr()[...] if CLIP_COLUMNS[k] is STR else g[k][...]).tolist()
        except OSError as exc:
            raise Damaged([(0, g[k].shape[0] - 1)], str(exc), f"clips/{k}") from None
    if "support" in g:  # schema 2
        out["support"] = g["support"].asstr()[...].tolist()
    return out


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


class Damaged(Exception):
    def __init__(self, rows: list[tuple[int, int]], detail: str, dataset: str = ""):
        self.rows, self.detail, self.dataset = rows, detail, dataset


def read_rows(ds: h5py.Dataset, lo: int, m: int, buf: np.ndarray) -> None:
    """ds[lo:lo + m] -> buf[:m]; on a read error, find the chunks that fail and raise Damaged."""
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
    raise Damaged(bad or [(lo, lo + m - 1)], detail)


def clips_of(rows: list[tuple[int, int]], clips: list[ClipInfo]) -> list[str]:
    return [c.name for c in clips if any(a < c.stop and b >= c.start for a, b in rows)]


def find_damage(path: str | os.PathLike, clips: list[ClipInfo]) -> list[Damage]:
    """Read every chunk of every dataset of a library and list the damaged ones (HDF5 verifies
    each chunk's checksum on read); also checks the digest of the clip table."""
    path = Path(path)
    found: list[Damage] = []
    with open_h5(path) as h:
        datasets: list[tuple[str, h5py.Dataset]] = []
        h.visititems(
            lambda name, obj: (
                datasets.append((name, obj)) if isinstance(obj, h5py.Dataset) else None
            )
        )
        for name, ds in datasets:
            if ds.dtype.kind == "O" or ds.shape[0] == 0:
                continue  # strings: covered by the digest
            block = ds.chunks[0] * max(1, READ_BLOCK // ds.chunks[0]) if ds.chunks else READ_BLOCK
            buf = np.empty((min(block, ds.shape[0]), *ds.shape[1:]), dtype=ds.dtype)
            rows: list[tuple[int, int]] = []
            detail = ""
            for lo in range(0, ds.shape[0], block):
                try:
                    read_rows(ds, lo, min(block, ds.shape[0] - lo), buf)
                except Damaged as d:
                    rows += d.rows
                    detail = d.detail
            if rows:
                found.append(
                    Damage(
                        name,
                        rows,
                        clips_of(rows, clips) if name.startswith("frames/") else [],
                        detail,
                    )
                )
        if "digest" in h.attrs:
            try:
                columns = read_columns(h)
            except Damaged:
                columns = None  # a damaged clip table chunk is reported above
            if columns is not None and digest(columns) != plain(h.attrs["digest"]):
                found.append(Damage("clips", [], [], "digest mismatch"))
    return found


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


def open_h5(path: Path) -> h5py.File:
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
