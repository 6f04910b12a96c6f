"""Quality targets of the viewer: which figures the clip list shows and where a clip is flagged.

Plain data in `data/viewer.toml` (read its header); this module only reads it.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

from ..robot import data_path


@dataclass(frozen=True)
class Column:
    """One figure of the clip list: `key` in the clip's quality (or eval row), headed `label`, in
    `unit`, flagged above `max`."""

    key: str
    label: str
    unit: str
    max: float

    def over(self, value) -> bool:
        return value is not None and not math.isnan(float(value)) and float(value) > self.max


@dataclass(frozen=True)
class FrameTargets:
    """Targets of the per-frame figures (metrics.FrameMetrics), in their units."""

    keypoint_err_mm: float = 100.0
    foot_slide_cm_s: float = 10.0
    penetration_mm: float = 10.0


@dataclass(frozen=True)
class Targets:
    clip: tuple[Column, ...]
    eval: tuple[Column, ...]
    frame: FrameTargets


def load_targets(path: str | Path | None = None) -> Targets:
    """The targets of `path` (default: the bundled data/viewer.toml)."""
    path = Path(path) if path is not None else data_path("viewer.toml")
    doc = tomllib.loads(path.read_text())
    try:
        return Targets(
            clip=tuple(_column(c) for c in doc["clip"]),
            eval=tuple(_column(c) for c in doc["eval"]),
            frame=FrameTargets(**{k: float(v) for k, v in doc["frame"].items()}),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: malformed viewer targets ({exc!r}); see its header") from None


def _column(c: dict) -> Column:
    return Column(c["key"], c["label"], c.get("unit", ""), float(c["max"]))
