"""Motion library: writer (resample, FK, velocities, atomic appends), reader (validation, gathers)."""

import json
import os

import h5py
import numpy as np
import pytest
import torch

from stubborn.motionlib.library import SCHEMA_VERSION, LibraryError, LibraryWriter, MotionLibrary
from stubborn.motionlib.trajectory import (
    RobotTrajectory,
)
from tests.fixtures.trajectories import walk_trajectory


def write_lib(path, *trajs, **kw):
    with LibraryWriter(path, **kw) as w:
        for t in trajs:
            w.add(t)
    return path


def test_write_open_gather_roundtrip(tmp_path):
    path = write_lib(
        tmp_path / "lib.h5", walk_trajectory("a"), walk_trajectory("b", seconds=1.0, seed=1)
    )
    lib = MotionLibrary.open(path)
    assert lib.schema_version == SCHEMA_VERSION and lib.fps == 50.0
    assert [c.name for c in lib.clips] == ["a", "b"]
    a, b = lib.clips
    assert a.start == 0 and b.start == a.length and lib.num_frames == a.length + b.length
    assert a.source_fps == 30.0 and a.source_format == "synthetic"
    g = lib.gather(np.array([0, a.length - 1, a.length]))
    assert g["body_pos_w"].shape == (3, len(lib.body_names), 3)
    clip, local = lib.clip_and_frame(np.array([a.length - 1, a.length + 2]))
    assert clip.tolist() == [0, 1] and local.tolist() == [a.length - 1, 2]
    assert lib.frames_left[a.length - 1] == 0 and lib.frames_left[0] == a.length - 1

    tl = MotionLibrary.open(
        path, device="cpu", bodies=["pelvis", "torso_link"], fields=["body_pos_w", "joint_pos"]
    )
    idx = torch.tensor([3, a.length + 1])
    gt = tl.gather(idx)
    assert set(gt) == {"body_pos_w", "joint_pos"} and gt["body_pos_w"].shape == (2, 2, 3)
    torso = lib.all_body_names.index("torso_link")
    np.testing.assert_allclose(
        gt["body_pos_w"][:, 1].numpy(), lib.field("body_pos_w")[[3, a.length + 1], torso]
    )
    assert isinstance(tl.frames_left, torch.Tensor)


def test_append_resume_and_refusals(tmp_path):
    path = write_lib(tmp_path / "lib.h5", walk_trajectory("a"))
    with pytest.raises(LibraryError, match="exists"):
        LibraryWriter(path)
    write_lib(path, walk_trajectory("b"), append=True)
    assert [c.name for c in MotionLibrary.open(path).clips] == ["a", "b"]
    with pytest.raises(LibraryError, match="already in the library"):
        write_lib(path, walk_trajectory("a"), append=True)
    assert [c.name for c in MotionLibrary.open(path).clips] == [
        "a",
        "b",
    ]  # failed append left it intact
    with pytest.raises(LibraryError, match="cannot append clips at 30"):
        LibraryWriter(path, append=True, fps=30.0)
    write_lib(path, walk_trajectory("c"), overwrite=True)
    assert [c.name for c in MotionLibrary.open(path).clips] == ["c"]
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_refuses_other_robot(tmp_path):
    path = write_lib(tmp_path / "lib.h5", walk_trajectory("a"))
    with h5py.File(path, "r+") as h:
        h.attrs["robot_fingerprint"] = "0123456789abcdef"
    with pytest.raises(LibraryError, match="different robots"):
        LibraryWriter(path, append=True)
    with pytest.raises(LibraryError, match="expected"):
        MotionLibrary.open(path, expected_fingerprint="fedcba9876543210")


def test_interrupt_commits_clips_done_and_crash_leaves_nothing(tmp_path):
    path = tmp_path / "lib.h5"
    with pytest.raises(KeyboardInterrupt), LibraryWriter(path) as w:
        w.add(walk_trajectory("a"))
        raise KeyboardInterrupt
    assert [c.name for c in MotionLibrary.open(path).clips] == ["a"]
    with pytest.raises(RuntimeError), LibraryWriter(path, append=True) as w:
        w.add(walk_trajectory("b"))
        raise RuntimeError("worker died")
    assert [c.name for c in MotionLibrary.open(path).clips] == ["a"]
    assert sorted(os.listdir(tmp_path)) == ["lib.h5"]


def test_bad_trajectories_are_refused_with_clip_and_frame(tmp_path):
    bad = walk_trajectory("nan")
    bad.joint_pos[7, 3] = np.nan
    with LibraryWriter(tmp_path / "lib.h5") as w:
        with pytest.raises(LibraryError, match=r"clip 'nan'.*frame 7"):
            w.add(bad)
        empty = RobotTrajectory(
            "empty", 30.0, np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 29))
        )
        with pytest.raises(LibraryError, match="no frames"):
            w.add(empty)
        w.add(walk_trajectory("ok"))
    assert [c.name for c in MotionLibrary.open(tmp_path / "lib.h5").clips] == ["ok"]


@pytest.mark.parametrize(
    "damage, message",
    [
        ("schema", "schema version 99"),
        ("missing", "missing dataset frames/joint_vel"),
        ("nan", r"clip 'b'.*NaN or Inf at frame 4"),
        ("shape", "has shape"),
        ("empty_clip", "clip is empty"),
    ],
)
def test_damaged_libraries_are_refused(tmp_path, damage, message):
    path = write_lib(tmp_path / "lib.h5", walk_trajectory("a"), walk_trajectory("b"))
    with h5py.File(path, "r+") as h:
        if damage == "schema":
            h.attrs["schema_version"] = 99
        elif damage == "missing":
            del h["frames/joint_vel"]
        elif damage == "nan":
            start = int(h["clips/start"][1])
            h["frames/body_pos_w"][start + 4, 2, 1] = np.nan
        elif damage == "shape":
            h["frames/root_pos"].resize(5, axis=0)
        elif damage == "empty_clip":
            h["clips/length"][0] = 0
    with pytest.raises(LibraryError, match=message):
        MotionLibrary.open(path)


def test_not_hdf5(tmp_path):
    p = tmp_path / "x.h5"
    p.write_text("hello")
    with pytest.raises(LibraryError, match="not an HDF5 file"):
        MotionLibrary.open(p)


def test_attributes(tmp_path):
    path = write_lib(tmp_path / "lib.h5", walk_trajectory("a"))
    with h5py.File(path) as h:
        assert json.loads(h.attrs["joint_names"])[0] == "left_hip_pitch_joint"
        assert "stubborn" in h.attrs["writer"]
        assert len(h.attrs["robot_fingerprint"]) == 16
