"""The commands that write, on a machine that says no: a full disk (one line, exit code 2, the old
file as it was, no temporary file or lock), SIGTERM (retarget commits what it has; a second
signal ends at once)."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.motionlib.library import LibraryWriter, MotionLibrary
from stubborn.retarget.io.bvh import write_clip
from tests.fixtures.disk import enospc, fill, small_disk  # noqa: F401 (a fixture)
from tests.fixtures.synthetic import make_lafan1_walk
from tests.fixtures.trajectories import walk_trajectory

runner = CliRunner()


def _library(path):
    with LibraryWriter(path) as w:
        w.add(walk_trajectory("walk", seconds=1.0))
    return path


def _error_line(result) -> str:
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert "Traceback" not in result.output
    assert lines[-1].startswith("error: "), result.output
    return lines[-1]


def test_retarget_on_a_full_disk(small_disk):  # noqa: F811
    fill(small_disk, leave=1_000_000)
    out = small_disk / "lib.h5"
    result = runner.invoke(app, ["retarget", "-o", str(out), "--jobs", "1"])
    assert result.exit_code == 2
    line = _error_line(result)
    assert f"{out}: no space left on the device for clip 'sample_walk': needs " in line
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]  # no temp file, no lock


def test_resume_says_up_front_that_the_copy_does_not_fit(small_disk):  # noqa: F811
    out = _library(small_disk / "lib.h5")
    before = hashlib.sha256(out.read_bytes()).hexdigest()
    fill(small_disk, leave=out.stat().st_size // 2)
    result = runner.invoke(app, ["retarget", "-o", str(out), "--resume", "--jobs", "1"])
    assert result.exit_code == 2
    line = _error_line(result)
    assert "for the copy of the library" in line and "needs" in line and "free in" in line
    assert hashlib.sha256(out.read_bytes()).hexdigest() == before
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler", "lib.h5"]


def test_import_and_export_motion_on_a_full_disk(tmp_path, small_disk, monkeypatch):  # noqa: F811
    lib = _library(tmp_path / "lib.h5")
    npz = tmp_path / "walk.npz"
    args = ["export-motion", str(lib), "--clip", "walk", "-o", str(npz)]
    assert runner.invoke(app, args).exit_code == 0
    fill(small_disk, leave=200_000)
    result = runner.invoke(app, ["import-motion", str(npz), "-o", str(small_disk / "in.h5")])
    assert result.exit_code == 2 and "no space left on the device" in _error_line(result)
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]
    # export: a disk that fails while writing (faked): the old file stays
    before = npz.read_bytes()
    monkeypatch.setattr(np, "savez", enospc)
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert _error_line(result).startswith(f"error: {npz}: no space left on the device: needs ")
    assert npz.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name != "disk") == ["lib.h5", "walk.npz"]


def _wait_for(predicate, proc, timeout: float = 240.0) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < end, "timed out"
        time.sleep(0.2)


def test_sigterm_to_the_process_group_commits_the_clips_done(tmp_path):
    """What Slurm does: SIGTERM to every process, the retarget workers too: exit 128 + 15, the
    clips done are in the library, no temporary file or lock and no process is left. The temporary
    file appears when the first clip is being written, and a signal during a clip's write drops
    that clip, so a signal that comes too early commits nothing (and leaves nothing): the test
    then signals later, until one run is stopped with some clips done and some not."""
    src = tmp_path / "src"
    src.mkdir()
    names = {f"walk{i}" for i in range(8)}
    for i in range(8):  # 40 s clips, seconds of work each: most are undone when the signal comes
        write_clip(src / f"walk{i}.bvh", make_lafan1_walk(40.0, 30.0, seed=i + 1))
    done = []
    for attempt, delay in enumerate((1.0, 4.0, 10.0)):
        folder = tmp_path / f"run{attempt}"
        folder.mkdir()
        out = folder / "lib.h5"
        cmd = [sys.executable, "-m", "stubborn.cli.main", "retarget", str(src), "-o", str(out)]
        proc = subprocess.Popen(
            [*cmd, "--jobs", "2"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,  # its own process group, as a job's
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        _wait_for(lambda folder=folder: any(folder.glob(".lib.h5.*.tmp")), proc)
        time.sleep(delay)
        os.killpg(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
        assert "interrupted (SIGTERM)" in err and "Traceback" not in err
        _assert_group_ends(proc.pid)
        if not out.exists():  # signalled inside the first clip's write: nothing committed
            assert list(folder.iterdir()) == []
            done.append(0)
            continue
        assert [p.name for p in folder.iterdir()] == ["lib.h5"]
        clips = [c.name for c in MotionLibrary.open(out).clips]
        assert clips and set(clips) <= names
        done.append(len(clips))
        if len(clips) < 8:
            break
    assert 0 < done[-1] < 8, f"clips committed per run: {done}"


def _assert_group_ends(pgid: int, timeout: float = 60.0) -> None:
    """No process of the group outlives the command."""
    end = time.monotonic() + timeout
    while True:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return
        assert time.monotonic() < end, "a worker process outlived the command"
        time.sleep(0.2)


def test_a_second_signal_ends_at_once(tmp_path):
    flag = tmp_path / "cleaning"
    script = textwrap.dedent(f"""
        import pathlib, time
        from stubborn.cli.common import Stopped, stop_signals
        with stop_signals():
            try:
                pathlib.Path({str(tmp_path / "ready")!r}).touch()
                time.sleep(60)
            except Stopped:
                pathlib.Path({str(flag)!r}).touch()
                time.sleep(60)  # a long clean-up the second signal cuts short
        print("not reached")
    """)
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    _wait_for(lambda: (tmp_path / "ready").exists(), proc, 60)
    proc.send_signal(signal.SIGTERM)
    _wait_for(flag.exists, proc, 60)
    proc.send_signal(signal.SIGHUP)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGHUP and "not reached" not in out
