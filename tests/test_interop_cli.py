"""Import from Unitree CSV / GMR pickle / BeyondMimic npz, export to BeyondMimic, inspect-motion CLI."""

import json
import pickle

import numpy as np
import pytest
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.motionlib import quat as Q
from stubborn.motionlib.interop import TrajectoryFileError, read_trajectory
from stubborn.motionlib.library import MotionLibrary
from tests.motion_fixtures import walk_trajectory

runner = CliRunner()


def write_unitree_csv(path, tr):
    rows = np.concatenate([tr.root_pos, Q.wxyz_to_xyzw(tr.root_quat), tr.joint_pos], axis=1)
    np.savetxt(path, rows, delimiter=",", fmt="%.6f")


def write_gmr(path, tr):
    with open(path, "wb") as f:
        pickle.dump({"fps": tr.fps, "root_pos": tr.root_pos, "root_rot": Q.wxyz_to_xyzw(tr.root_quat),
                     "dof_pos": tr.joint_pos, "local_body_pos": None, "link_body_list": None}, f)


@pytest.fixture()
def sources(tmp_path):
    tr = walk_trajectory("walk", fps=30.0)
    write_unitree_csv(tmp_path / "dance1_subject1.csv", tr)
    write_gmr(tmp_path / "walk_gmr.pkl", tr)
    return tmp_path, tr


def test_read_formats_convert_quaternions(sources):
    d, tr = sources
    for name in ("dance1_subject1.csv", "walk_gmr.pkl"):
        got = read_trajectory(d / name)
        np.testing.assert_allclose(Q.canonical(got.root_quat), Q.canonical(tr.root_quat), atol=1e-5)
        np.testing.assert_allclose(got.joint_pos, tr.joint_pos, atol=1e-5)
        assert got.fps == 30.0


def test_import_export_roundtrip_through_beyondmimic(sources):
    d, tr = sources
    lib_path = d / "lib.h5"
    r = runner.invoke(app, ["import-motion", str(d / "dance1_subject1.csv"), str(d / "walk_gmr.pkl"), "-o", str(lib_path)])
    assert r.exit_code == 0, r.output
    lib = MotionLibrary.open(lib_path)
    assert [c.name for c in lib.clips] == ["dance1_subject1", "walk_gmr"]
    r = runner.invoke(app, ["export-motion", str(lib_path), "--clip", "walk_gmr", "-o", str(d / "bm.npz")])
    assert r.exit_code == 0, r.output
    bm = np.load(d / "bm.npz")
    for key in ("fps", "joint_pos", "joint_vel", "body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w"):
        assert key in bm.files
    assert bm["body_pos_w"].shape[1] == len(lib.body_names) and float(bm["fps"][0]) == 50.0
    # a BeyondMimic file imports back to the same clip
    back = read_trajectory(d / "bm.npz")
    c = lib.clip_fields("walk_gmr")
    np.testing.assert_allclose(back.joint_pos, c["joint_pos"], atol=1e-6)
    np.testing.assert_allclose(back.root_pos, c["root_pos"], atol=1e-6)


def test_bad_csv_is_refused_and_nothing_written(tmp_path):
    bad = tmp_path / "bad.csv"
    np.savetxt(bad, np.zeros((5, 30)), delimiter=",")
    with pytest.raises(TrajectoryFileError, match="30 columns per row, expected 36"):
        read_trajectory(bad)
    r = runner.invoke(app, ["import-motion", str(bad), "-o", str(tmp_path / "lib.h5")])
    assert r.exit_code == 2 and "bad.csv" in r.output
    assert not (tmp_path / "lib.h5").exists()


def test_nan_gmr_is_refused_with_frame(tmp_path):
    tr = walk_trajectory("w")
    tr.joint_pos[4, 0] = np.nan
    write_gmr(tmp_path / "w.pkl", tr)
    with pytest.raises(TrajectoryFileError, match="frame 4"):
        read_trajectory(tmp_path / "w.pkl")


def test_inspect_motion_table_json_plot_render(sources):
    d, _ = sources
    lib_path = d / "lib.h5"
    assert runner.invoke(app, ["import-motion", str(d / "walk_gmr.pkl"), "-o", str(lib_path)]).exit_code == 0
    r = runner.invoke(app, ["inspect-motion", str(lib_path)])
    assert r.exit_code == 0 and "walk_gmr" in r.output and "1 clips" in r.output
    r = runner.invoke(app, ["inspect-motion", str(lib_path), "--json"])
    s = json.loads(r.output)
    assert s["num_clips"] == 1 and s["clips"][0]["frames"] > 90
    assert s["runs"][0]["command"] == "import-motion" and s["runs"][0]["config"]["library_fps"] == 50.0
    assert s["clips"][0]["root_travel_m"] == pytest.approx(1.0, abs=0.1)
    assert s["clips"][0]["max_joint_speed"] == pytest.approx(0.2 * 2 * np.pi, rel=0.05)
    r = runner.invoke(app, ["inspect-motion", str(lib_path), "--clip", "walk_gmr", "--plot", str(d / "p.png"),
                            "--render", str(d / "r.gif"), "--seconds", "0.5"])
    assert r.exit_code == 0, r.output
    assert (d / "p.png").stat().st_size > 10_000 and (d / "r.gif").stat().st_size > 10_000
    import imageio.v3 as iio

    frames = iio.imread(d / "r.gif")
    assert frames.shape[0] >= 5 and frames.std() > 10  # not a blank picture


@pytest.mark.parametrize("content", [b"not hdf5 at all", None])
def test_inspect_bad_library_exit_2(tmp_path, content):
    p = tmp_path / "x.h5"
    if content:
        p.write_bytes(content)
    r = runner.invoke(app, ["inspect-motion", str(p)])
    assert r.exit_code == 2 and "x.h5" in r.output


def test_inspect_unknown_clip(sources):
    d, _ = sources
    assert runner.invoke(app, ["import-motion", str(d / "walk_gmr.pkl"), "-o", str(d / "l.h5")]).exit_code == 0
    r = runner.invoke(app, ["inspect-motion", str(d / "l.h5"), "--clip", "nope"])
    assert r.exit_code == 2 and "no clip named 'nope'" in r.output
