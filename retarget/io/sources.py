"""Source motion files: format detection and reading into a HumanMotion.

`.bvh` files are read as BVH (LAFAN1 is recognised by its skeleton), `.npz` files as AMASS.
AMASS folders hold files that are not motions (a subject's `shape.npz`): those raise
`NotAMotionError`, which callers skip with a note.
"""

from __future__ import annotations

from pathlib import Path

from . import amass, bvh
from .human import HumanMotion, MotionFileError

SOURCE_FORMATS = ("bvh", "amass")
_SUFFIX = {".bvh": "bvh", ".npz": "amass"}


def detect_source_format(path: Path) -> str | None:
    """ "bvh", "amass" or None (not a motion file this tool reads) from the file name."""
    return _SUFFIX.get(path.suffix.lower())


def find_motion_files(paths: list[Path], fmt: str | None = None) -> list[tuple[Path, Path | None]]:
    """(file, root folder or None) for every motion file in `paths` (folders searched recursively,
    sorted), in argument order. Files given by name are kept whatever their suffix when `fmt`
    forces a format, so that a wrong file gets a clear per-clip error rather than silence."""
    found = []
    for p in paths:
        if p.is_dir():
            for f in sorted(q for q in p.rglob("*") if q.is_file() and not q.name.startswith(".")):
                if detect_source_format(f) if fmt is None else detect_source_format(f) == fmt:
                    found.append((f, p))
        elif p.exists():
            found.append((p, None))
        else:
            raise FileNotFoundError(f"{p}: no such file or folder")
    return found


def read_motion(
    path: Path, name: str, fmt: str | None = None, body_model: Path | None = None
) -> HumanMotion:
    """Read one file as `fmt` (default: by suffix). `body_model`: a user's SMPL+H/SMPL-X model for
    AMASS files (the built-in zero-shape skeleton otherwise). Raises MotionFileError /
    amass.NotAMotionError."""
    fmt = fmt or detect_source_format(path)
    if fmt == "bvh":
        motion = bvh.to_human_motion(bvh.parse_bvh(path), name=name)
    elif fmt == "amass":
        motion = amass.read_amass(path, body_model_path=body_model)
        motion.name = name
    else:
        raise MotionFileError(
            str(path), f"unknown motion format (suffix {path.suffix!r}); use --format bvh|amass"
        )
    return motion
