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
    """What Slurm does: SIGTERM to every process, the retarget workers too. The temporary file
    appears when the first clip is being written; a moment later that clip is in (a signal during
    a clip's write drops that clip, so the test does not signal at once); the library then holds
    the clips done, and no process is left."""
    src = tmp_path / "src"
    src.mkdir()
    for i in range(8):  # 12 s clips, seconds each: some are still undone when the signal comes
        write_clip(src / f"walk{i}.bvh", make_lafan1_walk(12.0, 30.0, seed=i + 1))
    out = tmp_path / "lib.h5"
    cmd = [sys.executable, "-m", "stubborn.cli.main", "retarget", str(src), "-o", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--jobs", "2"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a job's
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    _wait_for(lambda: any(tmp_path.glob(".lib.h5.*.tmp")), proc)
    time.sleep(1.5)  # the first clip's write (tens of ms) is over
    os.killpg(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "interrupted (SIGTERM)" in err and "Traceback" not in err
    clips = [c.name for c in MotionLibrary.open(out).clips]
    assert 1 <= len(clips) < 8 and set(clips) <= {f"walk{i}" for i in range(8)}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lib.h5", "src"]
    end = time.monotonic() + 60  # no process of the group outlives the command
    while True:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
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
