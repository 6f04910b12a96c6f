"""`inspect-motion --verify`: every chunk read (checksums) and every value checked, one report."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..trajectory import FRAME_FIELDS
from .checks import ValueChecks
from .integrity import DAMAGE_HELP, Damage, find_damage
from .reader import MotionLibrary
from .schema import ClipInfo, LibraryError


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
            out.append("to repair: " + DAMAGE_HELP)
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
