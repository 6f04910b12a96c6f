"""Writing files on a machine that can say no: atomic writes, free space, one message per failure.

Every command that writes (the library writer, export-motion, checkpoints, eval's reports, ...)
goes through here, so a full disk, a quota, a read-only or failing disk gives one
:class:`WriteError` naming the file, what failed and, for a full disk, the space needed and the
space free; the CLI prints it as one line with exit code 2. A write is atomic (a temporary file
next to the target, fsynced, renamed over it), so the previous file stays as it was and no
temporary file is left, whatever fails.
"""

from __future__ import annotations

import errno
import os
import re
import tempfile
from collections.abc import Callable
from pathlib import Path

_SPACE_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


class WriteError(OSError):
    """A file could not be written. ``str()`` is the whole message: file, problem, what to do."""

    def __init__(self, path: str | os.PathLike, problem: str, code: int = errno.EIO):
        super().__init__(code, problem, str(path))
        self.path = Path(path)
        self.problem = problem

    def __str__(self) -> str:
        return f"{self.path}: {self.problem}"


def fmt_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    raise AssertionError  # unreachable: the loop returns at GB


def free_bytes(path: str | os.PathLike) -> int:
    """Bytes an unprivileged writer may still use on the filesystem that holds ``path`` (or would
    hold it: the nearest existing folder above it)."""
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    st = os.statvfs(p)
    return st.f_bavail * st.f_frsize


def no_space(
    path: str | os.PathLike,
    needed: int | None,
    what: str = "",
    reason: str = "no space left on the device",
) -> WriteError:
    """The error for a write of ``needed`` bytes (None: not known) that does not fit; ``what``
    says what the space is for."""
    free = free_bytes(path)
    where = Path(path).absolute().parent
    need = f"needs {fmt_bytes(needed)}, " if needed is not None else ""
    return WriteError(
        path,
        f"{reason}{' for ' + what if what else ''}: {need}"
        f"{fmt_bytes(free)} free in {where}; free some space there or write elsewhere",
        errno.ENOSPC,
    )


def require_space(path: str | os.PathLike, needed: int, what: str = "") -> None:
    """Refuse, before writing anything, a write of ``needed`` bytes that cannot fit."""
    if needed > free_bytes(path):
        raise no_space(path, needed, what)


def error_code(exc: BaseException) -> int | None:
    """The errno of an OSError, or of h5py's RuntimeError that wraps one (HDF5 names it in the
    message: ``errno = 28``)."""
    code = getattr(exc, "errno", None)
    if code:
        return int(code)
    m = re.search(r"errno = (\d+)", str(exc))
    return int(m.group(1)) if m else None


def write_error(path: str | os.PathLike, exc: BaseException, needed: int | None = None):
    """The :class:`WriteError` for ``exc`` raised while writing ``path`` (``needed``: the bytes
    the write takes, where known)."""
    if isinstance(exc, WriteError):
        return exc
    code = error_code(exc)
    if code in _SPACE_ERRNOS:
        reason = "disk quota exceeded" if code == errno.EDQUOT else "no space left on the device"
        return no_space(path, needed, reason=reason)
    reason = os.strerror(code) if code else f"{type(exc).__name__}: {exc}"
    return WriteError(path, f"cannot write: {reason}", code or errno.EIO)


def fsync_file(path: str | os.PathLike) -> None:
    """Flush a written file to the disk (before the rename that publishes it: a power cut must
    not leave an empty file under the target's name)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temp_path(path: Path, suffix: str = ".tmp") -> Path:
    """A new empty temporary file next to ``path`` (same filesystem, so the rename is atomic):
    ``.NAME.XXXX`` + ``suffix`` (a writer that picks its format by the suffix needs its own)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def atomic_write(
    path: str | os.PathLike,
    write: Callable[[Path], object],
    *,
    size: int | None = None,
    mode: int | None = None,
    suffix: str = ".tmp",
) -> Path:
    """Write ``path`` atomically: ``write(tmp)`` fills a temporary file next to it, which is
    fsynced and renamed over ``path``. ``size`` (bytes, where known) is checked against the free
    space first. ``mode``: the file's permissions (default: what the umask gives a new file);
    ``suffix``: the temporary file's (see :func:`temp_path`).

    Any failure removes the temporary file and leaves ``path`` as it was; an OS error (disk full,
    quota, read-only, I/O) becomes a :class:`WriteError`.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if size is not None:
            require_space(path, size)
        tmp = temp_path(path, suffix)
    except OSError as exc:
        raise write_error(path, exc, size) from None
    try:
        write(tmp)
        os.chmod(tmp, mode if mode is not None else 0o666 & ~umask())
        fsync_file(tmp)
        os.replace(tmp, path)
    except OSError as exc:
        raise write_error(path, exc, size) from None
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_bytes(path: str | os.PathLike, data: bytes | memoryview, **kw) -> Path:
    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(data)

    return atomic_write(path, write, size=len(data), **kw)


def atomic_write_text(path: str | os.PathLike, text: str, **kw) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"), **kw)


def umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask
