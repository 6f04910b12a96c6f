"""Library integrity: checksums and damaged chunks, libraries without checksums, value checks,
unreadable files (one message and exit code 2 from every command that reads libraries), one
writer at a time (lock, stale lock of a killed run), no empty library, file mode."""

from __future__ import annotations

import fcntl
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.motionlib.library import (
    LibraryError,
    LibraryWriter,
    MotionLibrary,
    find_damage,
    verify_library,
)
from stubborn.motionlib.lock import lock_path_for
from stubborn.trainer.config import TrainCfg
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.train import StubbornRunner
from tests.fixtures.libraries import write_library
from tests.fixtures.trajectories import walk_trajectory

cli = CliRunner()


def write_lib(path, *trajs, **kw):
    with LibraryWriter(path, **kw) as w:
        for t in trajs:
            w.add(t)
    return path


def damage_chunk(path, dataset, frame, payload=None):
    """Overwrite 120 bytes inside the chunk of `dataset` holding `frame`, as a bad disk or an
    interrupted copy would (not through HDF5: the checksum is not updated)."""
    with h5py.File(path, "r") as h:
        ds = h[dataset]
        coord = (frame - frame % ds.chunks[0],) + (0,) * (ds.ndim - 1)
        info = ds.id.get_chunk_info_by_coord(coord)
        offset = info.byte_offset + (frame % ds.chunks[0]) * int(np.prod(ds.shape[1:])) * 4
    payload = np.full(30, 1e6, dtype=np.float32).tobytes() if payload is None else payload
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(payload)


def without_checksums(src, dst):
    """A copy of a library as written before checksums existed (no filter, no digest, no limits)."""
    with h5py.File(src, "r") as a, h5py.File(dst, "w") as b:
        for k, v in a.attrs.items():
            if k not in ("digest", "joint_limits"):
                b.attrs[k] = v
        for group in ("frames", "clips"):
            g = b.create_group(group)
            for name, ds in a[group].items():
                g.create_dataset(
                    name, data=ds[...], maxshape=(None, *ds.shape[1:]), chunks=ds.chunks
                )
    return dst


@pytest.fixture(scope="module")
def long_lib(tmp_path_factory):
    """Clip 'a' covers body_pos_w chunks 0 and 1 entirely (560 frames each), 'b' comes after."""
    path = tmp_path_factory.mktemp("long") / "lib.h5"
    return write_lib(
        path, walk_trajectory("a", seconds=24.0), walk_trajectory("b", seconds=2.0, seed=1)
    )


def test_every_dataset_is_checksummed_and_the_clip_table_digested(long_lib):
    with h5py.File(long_lib) as h:
        numeric = [ds for g in ("frames", "clips") for ds in h[g].values() if ds.dtype.kind != "O"]
        assert numeric and all(ds.fletcher32 for ds in numeric)
        assert len(h.attrs["digest"]) == 64 and "joint_limits" in h.attrs
    lib = MotionLibrary.open(long_lib)
    assert lib.checksummed and lib.verified
    assert find_damage(long_lib, lib.clips) == [] and verify_library(long_lib).ok


def test_damaged_chunk_names_file_dataset_frames_and_what_to_do(long_lib, tmp_path):
    path = tmp_path / "lib.h5"
    path.write_bytes(long_lib.read_bytes())
    damage_chunk(path, "frames/body_pos_w", 600)  # chunk 1: frames 560-1119, all in clip 'a'
    with pytest.raises(LibraryError) as err:
        MotionLibrary.open(path)
    msg = str(err.value)
    assert (
        str(path) in msg
        and "frames/body_pos_w is damaged (checksum mismatch) in frames 560-1119" in msg
    )
    assert "clip 'a' frames 560-1119" in msg and "--resume" in msg and "'b'" not in msg
    MotionLibrary.open(path, fields=["joint_pos"])  # the other datasets are intact

    report = verify_library(path)
    assert not report.ok and [d.dataset for d in report.damage] == ["frames/body_pos_w"]
    result = cli.invoke(app, ["inspect-motion", str(path), "--verify"])
    assert result.exit_code == 2 and "DAMAGED" in result.output and "clip 'a'" in result.output

    # Appending drops the damaged clip, so that it is written again; the result is whole.
    with LibraryWriter(path, append=True) as w:
        assert w.dropped == ["a"] and not w.has_clip("a") and w.has_clip("b")
        w.add(walk_trajectory("a", seconds=24.0))
    lib = MotionLibrary.open(path)
    assert [c.name for c in lib.clips] == ["b", "a"] and verify_library(path).ok
    ok = cli.invoke(app, ["inspect-motion", str(path), "--verify"])
    assert ok.exit_code == 0 and "OK" in ok.output


def test_damaged_clip_table_is_reported(long_lib, tmp_path):
    path = tmp_path / "lib.h5"
    path.write_bytes(long_lib.read_bytes())
    damage_chunk(path, "clips/start", 0, payload=b"\x07" * 8)
    with pytest.raises(
        LibraryError,
        match=r"clips/start is damaged \(checksum mismatch\) in rows 0-1 \(the clip table\); copy",
    ):
        MotionLibrary.open(path, fields=())
    assert cli.invoke(app, ["inspect-motion", str(path), "--verify"]).exit_code == 2
    # A changed name: strings carry no checksum, the digest sees it.
    fresh = write_lib(tmp_path / "fresh.h5", walk_trajectory("a"))
    with h5py.File(fresh, "r+") as h:
        h["clips/name"][0] = "z"
    with pytest.raises(LibraryError, match="clip table is damaged"):
        MotionLibrary.open(fresh, fields=())
    # The support boxes (schema 2) are strings too: the digest covers them.
    boxed = write_lib(tmp_path / "boxed.h5", walk_trajectory("a"))
    with h5py.File(boxed, "r+") as h:
        h["clips/support"][0] = '[{"lo": [0, 0], "hi": [1, 1], "top": 0.5, "frames": [[0, 9]]}]'
    with pytest.raises(LibraryError, match="clip table is damaged"):
        MotionLibrary.open(boxed, fields=())


def test_library_without_checksums_opens_and_value_checks_catch_a_wild_joint(long_lib, tmp_path):
    old = without_checksums(long_lib, tmp_path / "old.h5")
    lib = MotionLibrary.open(old)
    assert not lib.checksummed and lib.verified
    result = cli.invoke(app, ["inspect-motion", str(old)])
    assert result.exit_code == 0 and result.output.count("without checksums") == 1
    # The case: 120 bytes of joint_pos overwritten with 1e6 rad. No checksum to catch it.
    damage_chunk(old, "frames/joint_pos", 1250)
    with pytest.raises(
        LibraryError,
        match=r"clip 'b'.*joint_pos of \w+ is 1e\+06 rad at frame 51 \(global "
        r"frame 1250\), outside its range",
    ):
        MotionLibrary.open(old)
    assert MotionLibrary.open(old, verify=False).field("joint_pos").max() == 1e6
    assert cli.invoke(app, ["inspect-motion", str(old), "--no-verify"]).exit_code == 0
    verify = cli.invoke(app, ["inspect-motion", str(old), "--verify"])
    assert verify.exit_code == 2 and "no checksums" in verify.output and "frame 51" in verify.output


def test_appending_rewrites_an_old_library_with_checksums(long_lib, tmp_path):
    old = without_checksums(long_lib, tmp_path / "old.h5")
    write_lib(old, walk_trajectory("c", seconds=1.0), append=True)
    lib = MotionLibrary.open(old)
    assert lib.checksummed and [c.name for c in lib.clips] == ["a", "b", "c"]


@pytest.mark.parametrize(
    "damage, message",
    [
        ("quat", r"clip 'a'.*root_quat has norm 2 at frame 7"),
        ("body_quat", r"clip 'a'.*body_quat_w \(body \w+\) has norm 0 at frame 3"),
        ("joint_vel", r"clip 'b'.*joint_vel of \w+ is 5 rad/s at frame 9"),
        ("root_vel", r"clip 'b'.*body_lin_vel_w of pelvis is 3 m/s at frame 0"),
    ],
)
def test_value_checks_name_clip_and_frame(tmp_path, damage, message):
    path = write_lib(tmp_path / "lib.h5", walk_trajectory("a"), walk_trajectory("b", seed=1))
    with h5py.File(path, "r+") as h:  # written through HDF5: checksums are fine, values are not
        b = int(h["clips/start"][1])
        if damage == "quat":
            h["frames/root_quat"][7] = 2 * h["frames/root_quat"][7]
        elif damage == "body_quat":
            h["frames/body_quat_w"][3, 5] = 0.0
        elif damage == "joint_vel":
            h["frames/joint_vel"][b + 9, 4] = 5.0
        elif damage == "root_vel":
            h["frames/body_lin_vel_w"][b, 0] = [3.0, 0.0, 0.0]
    with pytest.raises(LibraryError, match=message):
        MotionLibrary.open(path)
    MotionLibrary.open(path, verify=False)


def test_writer_refuses_what_the_reader_would(tmp_path):
    bad = walk_trajectory("wild", fps=50.0)
    bad.joint_pos[20, 3] = 7.0
    with (
        LibraryWriter(tmp_path / "lib.h5") as w,
        pytest.raises(LibraryError, match=r"clip 'wild'.*joint_pos of \w+ is 7 rad at frame 20"),
    ):
        w.add(bad)


# -- unreadable files: one message, exit code 2, from every command that reads libraries -------
@pytest.fixture(scope="module")
def good(tmp_path_factory):
    return write_library(tmp_path_factory.mktemp("good") / "lib.h5", [("walk", 40, 0.4)])


@pytest.fixture(scope="module")
def ckpt(good, tmp_path_factory):
    cfg = TrainCfg(motions=good)
    cfg.env.num_envs = 1
    cfg.policy.actor_hidden_dims = [16]
    cfg.policy.critic_hidden_dims = [16]
    path = tmp_path_factory.mktemp("ckpt") / "model_0.pt"
    StubbornRunner(TrackingEnv(cfg.env, good), cfg, None).save(path)
    return path


def broken(kind, good, d):
    """A path of the given kind of unreadable library, and a cleanup function."""
    p = d / f"{kind}.h5"
    data = Path(good).read_bytes()
    if kind == "truncated":
        p.write_bytes(data[: len(data) // 3])
    elif kind == "empty":
        p.write_bytes(b"")
    elif kind == "not_hdf5":
        p.write_text("walk1_subject1,0.1,0.2\n")
    elif kind == "directory":
        p.mkdir()
    elif kind == "damaged":
        p.write_bytes(data)
        damage_chunk(p, "frames/joint_pos", 10)
    elif kind == "locked":  # open for writing elsewhere: HDF5 takes an exclusive flock
        p.write_bytes(data)
        fd = os.open(p, os.O_RDONLY)
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return p, lambda: os.close(fd)
    return p, lambda: None


MESSAGES = {
    "truncated": "is truncated:",
    "empty": "is empty (0 bytes)",
    "not_hdf5": "is not an HDF5 file",
    "directory": "is a directory",
    "damaged": "frames/joint_pos is damaged (checksum mismatch)",
    "locked": "is open for writing in another program",
}


def commands(lib, ckpt, tmp):
    return {
        "inspect-motion": ["inspect-motion", lib],
        "export-motion": ["export-motion", lib, "--clip", "walk", "-o", str(tmp / "x.npz")],
        "train": [
            "train",
            "--motions",
            lib,
            "--num-envs",
            "1",
            "--max-iterations",
            "1",
            "--run-dir",
            str(tmp / "run"),
        ],
        "eval": ["eval", str(ckpt), "--motions", lib],
        "play": ["play", str(ckpt), "--motions", lib, "--clip", "walk", "-o", str(tmp / "x.mp4")],
        "retarget --resume": ["retarget", "-o", lib, "--resume", "--jobs", "1"],
    }


@pytest.mark.parametrize("kind", list(MESSAGES))
def test_unreadable_library_gives_one_message_and_exit_2_everywhere(kind, good, ckpt, tmp_path):
    path, cleanup = broken(kind, good, tmp_path)
    try:
        for name, args in commands(str(path), ckpt, tmp_path).items():
            if kind == "damaged" and name == "retarget --resume":
                continue  # resuming is the repair: it drops the damaged clips (tested above)
            result = cli.invoke(app, args)
            assert result.exit_code == 2, (name, result.output)
            assert MESSAGES[kind] in result.output and str(path) in result.output, (
                name,
                result.output,
            )
            assert "Traceback" not in result.output and result.output.count("error:") == 1, (
                result.output
            )
            assert not (tmp_path / "run").exists() and not (tmp_path / "x.npz").exists()
    finally:
        cleanup()


# -- one writer at a time ----------------------------------------------------------------------
HOLDER = textwrap.dedent("""
    import os, sys, time
    from stubborn.motionlib.library import LibraryWriter
    from tests.fixtures.trajectories import walk_trajectory
    w = LibraryWriter(sys.argv[1], append=True)
    w.add(walk_trajectory("theirs"))
    worker = os.fork()  # like retarget's worker pool: must not keep the lock if the parent dies
    if worker == 0:
        time.sleep(120)
        os._exit(0)
    print("ready", worker, flush=True)
    time.sleep(120)
""")


def test_second_writer_refuses_naming_the_first_and_a_killed_ones_lock_is_taken_over(tmp_path):
    path = write_lib(tmp_path / "lib.h5", walk_trajectory("first"))
    repo = str(Path(__file__).resolve().parents[3])
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(path)],
        stdout=subprocess.PIPE,
        cwd=repo,
        env={**os.environ, "PYTHONPATH": repo},
    )
    worker = None
    try:
        ready, worker = proc.stdout.readline().split()
        assert ready == b"ready"
        assert len(list(tmp_path.glob(".lib.h5.*.tmp"))) == 1
        with pytest.raises(LibraryError, match=rf"is being written by pid {proc.pid} on "):
            LibraryWriter(path, append=True)
        csv = tmp_path / "mine.csv"
        np.savetxt(
            csv, np.zeros((10, 36)) + np.r_[0, 0, 0.76, 0, 0, 0, 1, np.zeros(29)], delimiter=","
        )
        result = cli.invoke(app, ["import-motion", str(csv), "-o", str(path), "--append"])
        assert result.exit_code == 2 and f"pid {proc.pid}" in result.output, result.output
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    try:
        # The killed writer's lock is stale (its forked worker still runs): the next writer takes
        # it over and removes the temp file it left.
        with LibraryWriter(path, append=True) as w:
            assert w.stale_lock is not None and w.stale_lock.pid == proc.pid
            assert [p.name for p in w.removed_temp_files][0].startswith(".lib.h5.")
            assert "took over the lock" in w.notes()[0]
            w.add(walk_trajectory("mine"))
    finally:
        if worker is not None:
            os.kill(int(worker), signal.SIGKILL)
    assert [c.name for c in MotionLibrary.open(path).clips] == ["first", "mine"]
    assert sorted(os.listdir(tmp_path)) == ["lib.h5", "mine.csv"]  # no lock, no temp file left


def test_writers_in_one_process_exclude_each_other_and_release(tmp_path):
    path = tmp_path / "lib.h5"
    w = LibraryWriter(path)
    with pytest.raises(LibraryError, match=rf"pid {os.getpid()} "):
        LibraryWriter(path)
    assert lock_path_for(path).exists()
    w.abort()
    assert not lock_path_for(path).exists()
    write_lib(path, walk_trajectory("a"))


# -- what a writer leaves --------------------------------------------------------------------------
def test_nothing_written_creates_nothing_and_leaves_an_existing_library_alone(tmp_path):
    path = tmp_path / "lib.h5"
    with LibraryWriter(path) as w:
        w.record_run("test", {})
    assert os.listdir(tmp_path) == []
    write_lib(path, walk_trajectory("a"))
    before = path.stat().st_mtime_ns
    with LibraryWriter(path, append=True) as w:
        w.record_run("test", {})
    assert path.stat().st_mtime_ns == before and sorted(os.listdir(tmp_path)) == ["lib.h5"]


def test_retarget_where_every_clip_fails_writes_no_library(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n")
    out = tmp_path / "out.h5"
    result = cli.invoke(app, ["retarget", str(src), "-o", str(out), "--jobs", "1"])
    assert result.exit_code == 1 and not out.exists(), result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src"]


def test_library_mode_follows_the_umask_and_a_rewrite_keeps_it(tmp_path):
    old = os.umask(0o027)
    try:
        path = write_lib(tmp_path / "lib.h5", walk_trajectory("a"))
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o640
    path.chmod(0o644)
    write_lib(path, walk_trajectory("b"), append=True)
    assert path.stat().st_mode & 0o777 == 0o644


def test_torch_open_after_verification(long_lib):
    lib = MotionLibrary.open(
        long_lib, device="cpu", bodies=["pelvis"], fields=["root_pos", "body_lin_vel_w"]
    )
    assert lib.verified and isinstance(lib.packed, torch.Tensor)
