"""motionlib/files.py: atomic writes, free-space checks and one message for a failed write."""

from __future__ import annotations

import errno

import pytest

from stubborn.motionlib import files
from stubborn.motionlib.files import (
    WriteError,
    atomic_write,
    atomic_write_text,
    error_code,
    require_space,
    write_error,
)
from tests.fixtures.disk import enospc, fill, small_disk  # noqa: F401 (a fixture)


def test_a_failed_write_leaves_the_old_file_and_no_temp_file(tmp_path):
    target = tmp_path / "report.json"
    target.write_text("old")
    with pytest.raises(WriteError) as err:
        atomic_write(target, enospc, size=10)
    assert str(err.value).startswith(f"{target}: no space left on the device: needs 10 B, ")
    assert err.value.errno == errno.ENOSPC
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"]


def test_a_write_that_cannot_fit_is_refused_before_anything_is_written(tmp_path, monkeypatch):
    monkeypatch.setattr(files, "free_bytes", lambda path: 1_500_000)
    target = tmp_path / "out.txt"
    with pytest.raises(WriteError, match=r"needs 2\.0 MB, 1\.5 MB free in "):
        atomic_write_text(target, "x" * 2_000_000)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(WriteError, match="for the copy: needs 2.0 MB"):
        require_space(target, 2_000_000, "the copy")


def test_h5py_errors_give_their_errno():
    h5 = RuntimeError("Unable to synchronously flush file (file write failed: errno = 28, ...)")
    assert error_code(h5) == errno.ENOSPC
    assert "no space left on the device" in str(write_error("lib.h5", h5))
    ro = write_error("lib.h5", OSError(errno.EROFS, "Read-only file system"))
    assert str(ro) == "lib.h5: cannot write: Read-only file system"


def test_a_real_full_disk(small_disk):  # noqa: F811
    fill(small_disk, leave=100_000)
    target = small_disk / "big.txt"
    with pytest.raises(WriteError, match="no space left on the device: needs 1.0 MB"):
        atomic_write_text(target, "x" * 1_000_000)
    # the size unknown up front: the write itself fails, and leaves nothing
    with pytest.raises(WriteError, match="no space left on the device"):
        atomic_write(target, lambda tmp: tmp.write_text("x" * 1_000_000))
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]
