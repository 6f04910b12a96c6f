"""The library writer on a machine that says no: a full disk (real, on a small tmpfs, and faked),
Ctrl-C in the middle of a clip. Whatever fails, the previous library stays as it was and neither
a temporary file nor the lock is left."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import textwrap

import h5py
import pytest

from stubborn.motionlib.files import WriteError
from stubborn.motionlib.library import LibraryWriter, MotionLibrary
from stubborn.motionlib.library import support as support_module
from tests.fixtures.disk import enospc, fill, small_disk  # noqa: F401 (a fixture)
from tests.fixtures.trajectories import walk_trajectory


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _write(path, *names, **kw):
    with LibraryWriter(path, **kw) as w:
        for i, name in enumerate(names):
            w.add(walk_trajectory(name, seconds=1.0, seed=i))


def test_a_full_disk_refuses_the_clip_and_leaves_nothing(small_disk):  # noqa: F811
    fill(small_disk, leave=500_000)
    lib = small_disk / "lib.h5"
    with pytest.raises(WriteError, match=r"lib\.h5: no space left on the device for clip 'a'"):
        _write(lib, "a")
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]


def test_an_append_whose_copy_cannot_fit_is_refused_up_front(small_disk):  # noqa: F811
    lib = small_disk / "lib.h5"
    _write(lib, "a")
    before = _digest(lib)
    fill(small_disk, leave=lib.stat().st_size // 2)
    w = LibraryWriter(lib, append=True)
    with pytest.raises(WriteError, match=r"for the copy of the library \(.* MB\) .*needs "):
        w.check_space()
    assert not w._lock.held  # refused: the writer let go of the library
    assert _digest(lib) == before
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler", "lib.h5"]


def test_hdf5_failing_on_a_full_disk_does_not_crash(small_disk):  # noqa: F811
    """Past the free-space check (faked away), HDF5 itself runs out of space: closing such a file
    normally makes h5py segfault at exit; the writer must abort cleanly. In a subprocess, so a
    crash shows as its exit code."""
    fill(small_disk, leave=700_000)
    script = textwrap.dedent(f"""
        from stubborn.motionlib import files
        files.free_bytes = lambda path: 10**12
        from stubborn.motionlib.files import WriteError
        from stubborn.motionlib.library import LibraryWriter
        from tests.fixtures.trajectories import walk_trajectory
        try:
            with LibraryWriter({str(small_disk / "lib.h5")!r}) as w:
                w.add(walk_trajectory("a", seconds=2.0))
        except WriteError as exc:
            print("WriteError:", exc)
    """)
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "WriteError:" in done.stdout and "no space left on the device" in done.stdout
    assert "Traceback" not in done.stderr  # no h5py errors printed from object destructors
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]


def test_a_write_error_while_appending_keeps_the_old_library(tmp_path, monkeypatch):
    lib = tmp_path / "lib.h5"
    _write(lib, "a")
    before = _digest(lib)
    monkeypatch.setattr(h5py.Dataset, "__setitem__", enospc)
    with pytest.raises(WriteError, match="no space left on the device"):
        _write(lib, "b", append=True)
    assert _digest(lib) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lib.h5"]


def test_ctrl_c_in_the_middle_of_a_clip_commits_the_clips_before_it(tmp_path, monkeypatch):
    lib = tmp_path / "lib.h5"
    real = support_module.write_support
    calls = []

    def interrupted(*args, **kwargs):  # the second clip's frames are written, its row is not
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr("stubborn.motionlib.library.writer.write_support", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _write(lib, "a", "b")
    got = MotionLibrary.open(lib)  # opens: shapes, checksums and values agree
    assert [c.name for c in got.clips] == ["a"] and got.num_frames == got.clips[0].length
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lib.h5"]
