"""`stubborn retarget`: folders, failing clips, --resume, --report, quickstart, Ctrl-C, AMASS."""

from __future__ import annotations

import json

import numpy as np
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.motionlib.library import MotionLibrary
from stubborn.retarget.io.bvh import write_clip
from tests.fixtures.amass_synthetic import (
    make_amass_walk,
    write_shape_npz,
    write_smplh_npz,
)
from tests.fixtures.synthetic import make_lafan1_walk

runner = CliRunner()


def _folder(tmp_path, bad: bool = True):
    src = tmp_path / "lafan"
    src.mkdir()
    for i in range(2):
        write_clip(src / f"walk{i + 1}_subject{i + 1}.bvh", make_lafan1_walk(2.0, 30.0, seed=i + 1))
    if bad:
        text = (src / "walk1_subject1.bvh").read_text().splitlines()
        text[-10] = " ".join(text[-10].split()[:-3])  # a frame with 3 numbers missing
        (src / "broken_subject3.bvh").write_text("\n".join(text) + "\n")
    return src


def test_folder_with_a_failing_clip_then_resume(tmp_path):
    src = _folder(tmp_path)
    out, report = tmp_path / "lib.h5", tmp_path / "report.json"
    result = runner.invoke(
        app, ["retarget", str(src), "-o", str(out), "--jobs", "1", "--report", str(report)]
    )
    assert result.exit_code == 1, result.output
    assert "broken_subject3" in result.output and "frame" in result.output
    lib = MotionLibrary.open(out)
    assert sorted(c.name for c in lib.clips) == ["walk1_subject1", "walk2_subject2"]
    assert lib.runs[-1]["command"] == "retarget" and lib.runs[-1]["config"]["solver"] == "mink"
    for clip in lib.clips:
        assert (
            clip.quality["joint_limit_violations"] == 0 and "foot_slide_mean_cm_s" in clip.quality
        )
        assert (
            clip.source_format == "lafan1-bvh" and clip.length == 99
        )  # 59 frame steps of 1/30 s at 50 Hz
    doc = json.loads(report.read_text())
    failed = [c for c in doc["clips"] if c["status"] == "failed"]
    assert (
        len(failed) == 1
        and failed[0]["frame"] is not None
        and "broken_subject3.bvh" in failed[0]["error"]
    )
    assert doc["summary"]["joint_limit_violations"]["max"] == 0

    # An existing library is refused without --resume/--overwrite (bad arguments: exit 2).
    assert runner.invoke(app, ["retarget", str(src), "-o", str(out), "--jobs", "1"]).exit_code == 2
    # --resume skips the clips already there; the broken one fails again, nothing is duplicated.
    result = runner.invoke(app, ["retarget", str(src), "-o", str(out), "--jobs", "1", "--resume"])
    assert result.exit_code == 1 and "2 clip(s) already" in result.output
    assert len(MotionLibrary.open(out, fields=()).clips) == 2
    # Repaired, it is added by the next --resume (with two worker processes).
    write_clip(src / "broken_subject3.bvh", make_lafan1_walk(2.0, 30.0, seed=3))
    result = runner.invoke(app, ["retarget", str(src), "-o", str(out), "--jobs", "2", "--resume"])
    assert result.exit_code == 0, result.output
    assert len(MotionLibrary.open(out, fields=()).clips) == 3


def test_quickstart_retargets_the_bundled_sample(tmp_path):
    out = tmp_path / "sample.h5"
    result = runner.invoke(app, ["retarget", "-o", str(out), "--jobs", "1"])
    assert result.exit_code == 0, result.output
    lib = MotionLibrary.open(out)
    assert [c.name for c in lib.clips] == ["sample_walk"]
    assert np.isfinite(lib.field("body_pos_w")).all()
    # Not a terminal: the quality table is one plain line per clip, not wrapped to 80 columns.
    assert any(line.split()[:2] == ["sample_walk", "120"] for line in result.stdout.splitlines())
    assert "┃" not in result.stdout
    # --json: stdout is one JSON document (the per-clip report), the rest goes to stderr.
    result = runner.invoke(
        app, ["retarget", "-o", str(out), "--jobs", "1", "--overwrite", "--json"]
    )
    assert result.exit_code == 0
    doc = json.loads(result.stdout)
    assert doc["clips"][0]["name"] == "sample_walk" and doc["clips"][0]["status"] == "ok"


def test_bad_arguments_exit_2(tmp_path):
    out = str(tmp_path / "x.h5")
    for args in (
        ["--solver", "ik"],
        ["--format", "fbx"],
        ["--fps", "0"],
        ["--resume", "--overwrite"],
    ):
        assert runner.invoke(app, ["retarget", "-o", out, *args]).exit_code == 2, args
    assert runner.invoke(app, ["retarget", str(tmp_path / "missing"), "-o", out]).exit_code == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    assert runner.invoke(app, ["retarget", str(empty), "-o", out]).exit_code == 2


def test_ctrl_c_keeps_a_valid_library(tmp_path, monkeypatch):
    import stubborn.retarget.batch as batch

    real = batch.retarget_jobs

    def interrupted(jobs, *args, **kwargs):
        results = real(jobs, *args, **kwargs)
        yield next(results)
        raise KeyboardInterrupt

    monkeypatch.setattr(batch, "retarget_jobs", interrupted)
    src = _folder(tmp_path, bad=False)
    out = tmp_path / "lib.h5"
    result = runner.invoke(app, ["retarget", str(src), "-o", str(out), "--jobs", "1"])
    assert result.exit_code == 130
    assert "interrupted" in result.output
    assert [c.name for c in MotionLibrary.open(out).clips] == ["walk1_subject1"]


def test_mixed_amass_and_bvh_folder(tmp_path):
    src = tmp_path / "mixed"
    (src / "ACCAD" / "s1").mkdir(parents=True)
    walk = make_amass_walk(2.0, 60.0)
    write_smplh_npz(
        src / "ACCAD" / "s1" / "walk_poses.npz", walk.trans, walk.root_orient, walk.pose_body, 60.0
    )
    write_shape_npz(src / "ACCAD" / "s1" / "shape.npz")
    write_clip(src / "walk1_subject1.bvh", make_lafan1_walk(2.0, 30.0, seed=1))
    out = tmp_path / "lib.h5"
    result = runner.invoke(app, ["retarget", str(src), "-o", str(out), "--jobs", "1"])
    assert result.exit_code == 0, result.output
    assert "skipped" in result.output and "shape.npz" in result.output
    lib = MotionLibrary.open(out, fields=())
    assert sorted((c.name, c.source_format) for c in lib.clips) == [
        ("ACCAD/s1/walk_poses", "amass-smplh"),
        ("walk1_subject1", "lafan1-bvh"),
    ]
    result = runner.invoke(
        app,
        ["retarget", str(src), "-o", str(tmp_path / "a.h5"), "--jobs", "1", "--format", "amass"],
    )
    assert (
        result.exit_code == 0 and len(MotionLibrary.open(tmp_path / "a.h5", fields=()).clips) == 1
    )


def test_start_end_cut_the_same_seconds_of_every_file(tmp_path):
    """A folder with --start/--end: every clip is those seconds of its file, named by the range;
    a file too short for the range fails by itself with the reason, the others are written."""
    src = _folder(tmp_path, bad=False)
    write_clip(src / "short_subject9.bvh", make_lafan1_walk(0.8, 30.0, seed=9))
    out, report = tmp_path / "seg.h5", tmp_path / "seg.json"
    args = ["retarget", str(src), "-o", str(out), "--jobs", "1", "--start", "0.5", "--end", "1.5"]
    result = runner.invoke(app, [*args, "--report", str(report)])
    assert result.exit_code == 1, result.output
    assert "short_subject9" in result.output and "past its end" in result.output
    lib = MotionLibrary.open(out)
    assert sorted(c.name for c in lib.clips) == [
        "walk1_subject1_0.5-1.5s",
        "walk2_subject2_0.5-1.5s",
    ]
    assert all(c.length == 51 for c in lib.clips)  # 1 s at 50 Hz, both ends kept
    assert [c.source_range_s for c in lib.clips] == [(0.5, 1.5), (0.5, 1.5)]
    doc = json.loads(report.read_text())
    ok = [c for c in doc["clips"] if c["status"] == "ok"]
    assert [c["source_frames"] for c in ok] == [31, 31] and ok[0]["source_range_s"] == [0.5, 1.5]
    # --resume knows the segments by their names; a bad range is refused before any work
    again = runner.invoke(app, [*args, "--resume"])
    assert "2 clip(s) already in" in again.output
    assert [c.source_range_s for c in MotionLibrary.open(out).clips] == [(0.5, 1.5), (0.5, 1.5)]
    bad = runner.invoke(app, ["retarget", str(src), "-o", str(out), "--start", "2", "--end", "1"])
    assert bad.exit_code == 2 and "--end must be" in bad.output


def test_repaired_source_glitches_are_counted_and_worst_windows_listed(tmp_path):
    """A walk whose BVH has a left knee turned half a turn for 2 frames and the root thrown 80 cm
    for one: `retarget` repairs and counts them (table and report), the clean walk has none;
    `inspect-motion --clip` lists the stored worst windows and how to render one."""
    src = tmp_path / "src"
    src.mkdir()
    clean = make_lafan1_walk(6.0, 30.0, seed=1)
    write_clip(src / "clean.bvh", clean)
    columns = clean.channel_columns()
    knee = columns[clean.joint_names.index("LeftLeg")][0]  # Zrotation, degrees
    clean.motion[80:82, knee] += 180.0
    clean.motion[120, columns[0][0]] += 80.0  # root Xposition, cm
    write_clip(src / "glitched.bvh", clean)
    out, report = tmp_path / "lib.h5", tmp_path / "report.json"
    result = runner.invoke(
        app, ["retarget", str(src), "-o", str(out), "--jobs", "1", "--report", str(report)]
    )
    assert result.exit_code == 0, result.output
    rows = {line.split()[0]: line.split() for line in result.output.splitlines() if line}
    header = rows["clip"]
    assert header[-4:] == ["fixed", "fr", "fixed", "j"]
    assert rows["glitched"][-2:] == ["3", "2"] and rows["clean"][-2:] == ["0", "0"]
    quality = {c["name"]: c["quality"] for c in json.loads(report.read_text())["clips"]}
    assert quality["glitched"]["source_repaired_frames"] == 3
    assert quality["glitched"]["source_repaired_joints"] == 2
    assert quality["clean"]["source_repaired_frames"] == 0
    # repaired, a glitch costs a few frames: elsewhere the robot moves as on the clean walk
    lib = MotionLibrary.open(out)
    a, b = (lib.clip_fields(n)["joint_pos"] for n in ("clean", "glitched"))
    glitches = np.array([81 / 30, 120 / 30])  # s

    def far(differ: np.ndarray, before: float, after: float) -> np.ndarray:
        since = differ[:, None] - glitches  # s after each glitch
        return ~((since > -before) & (since < after)).any(axis=1)

    t = np.arange(len(a)) / lib.fps  # s
    assert not far(t[np.abs(a - b).max(axis=1) > 0.1], 0.15, 0.15).any()
    # smaller differences fade within a second (the interaction mesh ties the hands to the
    # knees' neighbourhood: the arms move by < 0.02 rad, the wrists' near-aligned axes by < 0.1)
    assert not far(t[np.abs(a - b).max(axis=1) > 0.01], 0.15, 1.0).any()

    shown = runner.invoke(app, ["inspect-motion", str(out), "--clip", "clean"])
    assert shown.exit_code == 0, shown.output
    assert "worst 5 s windows of clean" in shown.output
    for label in ("keypoint error (mm)", "foot slide (cm/s)", "penetration (mm)"):
        assert label in shown.output
    start = lib.clip("clean").quality["worst_keypoint_err_mm_1_start_s"]
    assert f"--render clean.mp4 --start {start:.1f} --seconds 5" in shown.output
    doc = json.loads(runner.invoke(app, ["inspect-motion", str(out), "--json"]).output)
    windows = doc["clips"][0]["worst_windows"]["keypoint_err_mm"]
    assert windows[0]["end_s"] - windows[0]["start_s"] == 5.0 and windows[0]["value"] > 0
