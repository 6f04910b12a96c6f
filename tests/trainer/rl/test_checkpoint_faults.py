"""Checkpoints against the machine's faults: by wall time as well as by iterations, pruned,
refused whole on a full disk, resumed from a run folder past a damaged last one, and saved when
a scheduler sends SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.motionlib import files
from stubborn.trainer.rl.checkpoint import (
    load_checkpoint,
    numbered_checkpoints,
    prune_checkpoints,
)
from stubborn.trainer.train import train
from tests.fixtures.libraries import write_library
from tests.fixtures.training import tiny_cfg, tiny_train_args


@pytest.fixture(scope="module")
def lib(tmp_path_factory):
    d = tmp_path_factory.mktemp("faultlib")
    return write_library(d / "tiny.h5", [("walk", 30, 0.4), ("sway", 20, 0.0)])


def _numbers(folder) -> list[int]:
    return [it for it, _ in numbered_checkpoints(folder)]


def test_prune_keeps_the_last_few_and_every_nth(tmp_path):
    for it in range(1, 13):
        (tmp_path / f"model_{it}.pt").write_bytes(b"x")
    (tmp_path / "model_best.pt").write_bytes(b"x")  # not numbered: never touched
    gone = prune_checkpoints(tmp_path, keep_last=3, keep_every=5)
    assert _numbers(tmp_path) == [5, 10, 11, 12] and len(gone) == 8
    assert (tmp_path / "model_best.pt").exists()


def test_checkpoints_by_time_are_pruned(lib, tmp_path):
    # every iteration is "10 minutes later" (save_minutes ~ 0); by iterations, only the end's
    cfg = tiny_cfg(lib, tmp_path, max_iterations=4, save_interval=1000)
    cfg.runner.save_minutes, cfg.runner.keep_last, cfg.runner.keep_every = 1e-9, 2, 0
    train(cfg)
    assert _numbers(tmp_path) == [3, 4]
    assert load_checkpoint(tmp_path / "model_3.pt")["iter"] == 3
    assert not list(tmp_path.glob(".*.tmp"))


def test_resume_a_folder_skips_a_damaged_last_checkpoint(lib, tmp_path):
    run = tmp_path / "run"
    cli = CliRunner()
    args = [*tiny_train_args(lib, run), "--save-interval", "1"]
    assert cli.invoke(app, args).exit_code == 0
    last = run / "model_2.pt"
    last.write_bytes(last.read_bytes()[: last.stat().st_size // 2])  # a run killed mid-write
    result = cli.invoke(app, ["train", "--resume", str(run), "--max-iterations", "3"])
    assert result.exit_code == 0, result.output
    assert f"warning: skipping {last}: not a Stubborn checkpoint" in result.output
    assert f"resuming from {run / 'model_1.pt'}" in result.output
    assert "it 2/3" in result.output
    assert load_checkpoint(run / "model_3.pt")["iter"] == 3
    assert load_checkpoint(last)["iter"] == 2  # written again, whole


def test_a_full_disk_at_a_checkpoint_is_one_error(lib, tmp_path, monkeypatch):
    run = tmp_path / "run"
    cli = CliRunner()
    assert cli.invoke(app, [*tiny_train_args(lib, run), "--save-interval", "1"]).exit_code == 0
    before = (run / "model_2.pt").read_bytes()
    monkeypatch.setattr(
        files, "free_bytes", lambda path: 1000 if str(path).endswith(".pt") else 10**12
    )
    result = cli.invoke(app, ["train", "--resume", str(run), "--max-iterations", "4"])
    assert result.exit_code == 2, result.output
    line = result.output.strip().splitlines()[-1]
    assert line.startswith(f"error: {run / 'model_3.pt'}: no space left on the device: needs ")
    assert "Traceback" not in result.output
    assert (run / "model_2.pt").read_bytes() == before and not (run / "model_3.pt").exists()
    assert not list(run.glob(".*.tmp"))


def test_sigterm_saves_a_checkpoint(lib, tmp_path):
    run = tmp_path / "run"
    args = tiny_train_args(lib, run)
    args[args.index("--max-iterations") + 1] = "100000"
    proc = subprocess.Popen(
        [sys.executable, "-m", "stubborn.cli.main", *args, "--save-interval", "100000"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    end = time.monotonic() + 240
    while not list(run.glob("events.out.tfevents.*")):  # the training loop has started
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < end, "training did not start"
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err[-2000:]
    assert "interrupted: saved" in out and f"stopped (SIGTERM): resume with --resume {run}" in err
    (path,) = run.glob("model_*.pt")
    assert load_checkpoint(path)["iter"] == int(path.stem.split("_")[1])
    assert not list(run.glob(".*.tmp"))
