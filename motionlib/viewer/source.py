"""What the viewer reads: the clip tables of one or more libraries, read once, and one clip's
frames at a time, read on demand through h5py (a 1 GB library opens in well under a second and
memory stays at a few clips' worth); plus the per-clip rows of `stubborn eval --json` reports.
"""

from __future__ import annotations

import json
import os
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..library import LibraryError, MotionLibrary
from .metrics import (
    FrameMetricParams,
    FrameMetrics,
    Window,
    frame_metrics,
    robot_parts,
    worst_windows,
)

# Frame datasets a clip view reads (the library schema, README "The motion library").
_FIELDS = ("body_pos_w", "body_quat_w")


@dataclass
class ClipFrames:
    """One clip's frames as the viewer draws them: body_pos (T, B, 3) m and body_quat (T, B, 4)
    wxyz (world, the library's body order), keypoints (T, S, 3) m or None (no skeleton), the
    per-frame figures and their worst windows."""

    key: str
    fps: float
    body_pos: np.ndarray
    body_quat: np.ndarray
    keypoints: np.ndarray | None
    keypoint_names: list[str]
    boxes: list[dict]
    metrics: FrameMetrics
    windows: list[Window]

    @property
    def num_frames(self) -> int:
        return int(self.body_pos.shape[0])


@dataclass(frozen=True)
class ClipEntry:
    """One row of the clip list: `key` (the clip name, "<library stem>/<clip>" when several
    libraries are open, "<stem>#<position>/<clip>" for libraries of the same file name), the
    library it is in, its stored quality and its eval row (or {})."""

    key: str
    library: int
    name: str
    frames: int
    fps: float
    quality: dict
    eval: dict


class LibrarySource:
    """One library: its clip table (validated on open by MotionLibrary, no frames loaded) and an
    open h5py handle that reads a clip's slice when it is shown; the last `cache` clips stay in
    memory."""

    def __init__(self, path: str | os.PathLike, cache: int = 2):
        self.lib = MotionLibrary.open(path, fields=())
        self.path = Path(path)
        parts = robot_parts()
        if tuple(self.lib.all_body_names) != parts.body_names:
            raise LibraryError(
                path,
                f"its {len(self.lib.all_body_names)} bodies are not the bundled G1 model's "
                f"{len(parts.body_names)}: it was written for another robot model",
            )
        self._h5 = h5py.File(self.path, "r")
        self._lock = threading.Lock()  # h5py is not thread-safe; GUI callbacks run in threads
        self._cache: OrderedDict[str, ClipFrames] = OrderedDict()
        self._cache_size = cache

    def close(self) -> None:
        self._h5.close()

    def read(self, name: str, key: str, params: FrameMetricParams, targets) -> ClipFrames:
        """The frames of clip `name` (LibraryError naming file, clip and dataset if damaged)."""
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
            c = self.lib.clip(name)
            data = {}
            sets = [f"frames/{f}" for f in _FIELDS]
            if self.lib.source_keypoint_names:
                sets.append("frames/source_keypoints")
            for ds in sets:
                try:
                    data[ds] = np.asarray(self._h5[ds][c.start : c.stop], dtype=np.float64)
                except OSError as exc:  # a failed Fletcher-32 checksum, a truncated file
                    raise LibraryError(
                        self.path,
                        f"{ds}, frames {c.start}-{c.stop - 1}, cannot be read ({exc}); copy the "
                        "library again from a good copy, or rebuild the clip",
                        clip=name,
                    ) from None
            kp = data.get("frames/source_keypoints")
            if kp is not None and np.isnan(kp).all():
                kp = None
            metrics = frame_metrics(
                data["frames/body_pos_w"],
                data["frames/body_quat_w"],
                kp,
                self.lib.source_keypoint_names,
                c.source_format,
                c.support,
                self.lib.fps,
                params,
            )
            frames = ClipFrames(
                key,
                self.lib.fps,
                data["frames/body_pos_w"],
                data["frames/body_quat_w"],
                kp,
                list(self.lib.source_keypoint_names),
                list(c.support),
                metrics,
                worst_windows(metrics, targets, self.lib.fps, params),
            )
            self._cache[key] = frames
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
            return frames


def load_eval(path: str | os.PathLike) -> tuple[str, dict[str, dict]]:
    """(library path the report names, clip name -> its nominal rollout row) of a report written
    by `stubborn eval --json` / `--json-out` (trainer/evaluate.py EvalReport.to_dict)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such evaluation report (write one with `stubborn eval --json-out`)"
        )
    try:
        doc = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(
            f"{path}: not a JSON file ({exc}); expected `stubborn eval --json` output"
        ) from None
    rows = doc.get("clips") if isinstance(doc, dict) else None
    if not isinstance(rows, list) or not all(isinstance(r, dict) and "clip" in r for r in rows):
        raise ValueError(
            f"{path}: not a `stubborn eval --json` report (no 'clips' list of rows with a 'clip' name)"
        )
    return str(doc.get("library", "")), {str(r["clip"]): r for r in rows}


def clip_entries(sources: list[LibrarySource], evals: list[tuple[str, dict]]) -> list[ClipEntry]:
    """The rows of the clip list. An eval report's rows go to the clips of the same name in the
    library the report names, or, if that library is not open, in every open library."""
    several = len(sources) > 1
    stems = [s.path.stem for s in sources]
    out = []
    for i, src in enumerate(sources):
        # libraries of the same file name (in different folders) are told apart by their position
        stem = stems[i] if stems.count(stems[i]) == 1 else f"{stems[i]}#{i + 1}"
        mine = {}
        for library, rows in evals:
            named = [s for s in sources if library and _same_file(s.path, library)]
            if not named or named[0] is src:
                mine.update(rows)
        for c in src.lib.clips:
            key = f"{stem}/{c.name}" if several else c.name
            out.append(
                ClipEntry(key, i, c.name, c.length, src.lib.fps, c.quality, mine.get(c.name, {}))
            )
    return out


def _same_file(a: Path, b: str) -> bool:
    try:
        return Path(b).exists() and os.path.samefile(a, b)
    except OSError:
        return False
