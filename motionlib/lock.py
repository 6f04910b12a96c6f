"""One writer per motion library: an advisory lock file next to it that names its holder.

A writer takes ``.NAME.lock`` (next to ``NAME``) with an exclusive ``flock`` and writes into it
who holds it (pid, host, command, start time). A second writer finds the lock taken and refuses
with those details instead of racing the first one (both would build a temporary copy and the
later rename would drop the other's clips). The kernel releases a ``flock`` when its process dies,
so a lock left by a killed run is free at once; its leftover holder record tells the next writer
that the previous run died (it is "stale") and that the temporary files it left are garbage.

Where ``flock`` is not supported (some network filesystems), the record alone decides: a holder
on this host whose process is gone is stale; a holder on another host is trusted.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import time
import weakref
from dataclasses import dataclass
from pathlib import Path

_HELD: weakref.WeakSet[WriterLock] = weakref.WeakSet()  # the locks this process holds


def _close_in_child() -> None:
    # A forked child (e.g. a worker pool) shares the parent's lock; if it kept the descriptor, the
    # lock would outlive a killed parent in its orphaned workers. Children never write the library.
    for lock in list(_HELD):
        with contextlib.suppress(OSError, TypeError):
            os.close(lock._fd)
        lock._fd = None
    _HELD.clear()


os.register_at_fork(after_in_child=_close_in_child)


class LockHeld(RuntimeError):
    """Another live process holds the lock; ``holder`` says who."""

    def __init__(self, target: Path, lock_path: Path, holder: Holder):
        self.target, self.lock_path, self.holder = target, lock_path, holder
        super().__init__(
            f"{target}: is being written by {holder.describe()}; wait for it to finish "
            f"(if no such process is running, delete {lock_path})"
        )


@dataclass(frozen=True)
class Holder:
    """Who holds (or held) a lock."""

    pid: int
    host: str
    command: str
    started: str

    @classmethod
    def me(cls) -> Holder:
        return cls(
            os.getpid(),
            socket.gethostname(),
            " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
            time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        )

    @classmethod
    def parse(cls, text: str) -> Holder | None:
        try:
            d = json.loads(text)
            return cls(int(d["pid"]), str(d["host"]), str(d["command"]), str(d["started"]))
        except (ValueError, KeyError, TypeError):
            return None

    def describe(self) -> str:
        return f"pid {self.pid} on {self.host} (`{self.command}`, since {self.started})"

    def alive(self) -> bool:
        """False only when the process is known to be gone (same host, no such pid)."""
        if self.host != socket.gethostname():
            return True
        try:
            os.kill(self.pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # exists, owned by someone else
            return True
        return True


def lock_path_for(target: str | os.PathLike) -> Path:
    target = Path(target)
    return target.with_name(f".{target.name}.lock")


class WriterLock:
    """Exclusive lock on ``target`` for one writer (see the module docstring).

    ``acquire()`` raises :class:`LockHeld` naming the other process; after it, ``stale`` is the
    record of a dead previous holder whose lock was taken over (None if there was none).
    """

    def __init__(self, target: str | os.PathLike):
        self.target = Path(target)
        self.path = lock_path_for(self.target)
        self.stale: Holder | None = None
        self._fd: int | None = None

    def acquire(self) -> WriterLock:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                flocked = True
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise LockHeld(
                    self.target, self.path, holder or Holder(0, "?", "unknown", "?")
                ) from None
            except OSError as exc:
                if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
                    os.close(fd)
                    raise
                flocked = False  # no flock on this filesystem: the holder record decides
            # The previous holder may have unlinked the file between our open and our flock:
            # then we locked a file nobody else will look at, and must start again.
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        previous = _read_holder(fd)
        if (
            previous is not None
            and not flocked
            and previous.alive()
            and previous.pid != os.getpid()
        ):
            os.close(fd)
            raise LockHeld(self.target, self.path, previous)
        self.stale = previous
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(Holder.me().__dict__).encode(), 0)
        os.fsync(fd)
        self._fd = fd
        _HELD.add(self)
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:  # unlink while still holding it, so a waiting writer's inode check sees it is gone
            if os.fstat(self._fd).st_ino == os.stat(self.path).st_ino:
                self.path.unlink()
        except FileNotFoundError:
            pass
        _HELD.discard(self)
        os.close(self._fd)
        self._fd = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def __enter__(self) -> WriterLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def _read_holder(fd: int) -> Holder | None:
    data = os.pread(fd, 4096, 0)
    return Holder.parse(data.decode(errors="replace")) if data else None
