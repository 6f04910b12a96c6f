"""Import from Unitree CSV / GMR pickle / motion npz, export for mjlab and BeyondMimic, inspect-motion CLI."""

import json
import pickle

import numpy as np
import pytest
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.motionlib import quat as Q
from stubborn.motionlib.interop import TrajectoryFileError, motion_layouts, read_trajectory
from stubborn.motionlib.library import MotionLibrary
from stubborn.motionlib.robot import load_robot_config
from tests.fixtures.trajectories import walk_trajectory

runner = CliRunner()


def write_unitree_csv(path, tr):
    rows = np.concatenate([tr.root_pos, Q.wxyz_to_xyzw(tr.root_quat), tr.joint_pos], axis=1)
    np.savetxt(path, rows, delimiter=",", fmt="%.6f")


def write_gmr(path, tr):
    with open(path, "wb") as f:
        pickle.dump(
            {
                "fps": tr.fps,
                "root_pos": tr.root_pos,
                "root_rot": Q.wxyz_to_xyzw(tr.root_quat),
                "dof_pos": tr.joint_pos,
                "local_body_pos": None,
                "link_body_list": None,
            },
            f,
        )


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


@pytest.fixture()
def library(sources):
    d, _ = sources
    lib_path = d / "lib.h5"
    r = runner.invoke(
        app,
        [
            "import-motion",
            str(d / "dance1_subject1.csv"),
            str(d / "walk_gmr.pkl"),
            "-o",
            str(lib_path),
        ],
    )
    assert r.exit_code == 0, r.output
    return lib_path


def test_import_two_formats(library):
    lib = MotionLibrary.open(library)
    assert [c.name for c in lib.clips] == ["dance1_subject1", "walk_gmr"]
    assert [c.source_format for c in lib.clips] == ["unitree-csv", "gmr-pkl"]


@pytest.mark.parametrize("layout", ["mjlab", "beyondmimic"])
def test_export_in_the_consumers_order_and_back(library, tmp_path, layout):
    out = tmp_path / f"{layout}.npz"
    args = ["export-motion", str(library), "--clip", "walk_gmr", "-o", str(out), "--json"]
    r = runner.invoke(
        app, args + ([] if layout == "mjlab" else ["--format", layout])
    )  # mjlab: default
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["format"] == layout
    lay = motion_layouts()[layout]
    lib = MotionLibrary.open(library)
    c = lib.clip_fields("walk_gmr")
    with np.load(out) as f:
        bm = {k: f[k] for k in f.files}
    assert float(bm["fps"][0]) == 50.0 and bm["body_pos_w"].shape[1:] == (30, 3)
    assert list(bm["body_names"]) == list(lay.body_names)
    for i, name in enumerate(lay.body_names):  # every body axis entry is that body of the library
        b = lib.body_names.index(name)
        for key in ("body_pos_w", "body_quat_w", "body_lin_vel_w", "body_ang_vel_w"):
            np.testing.assert_array_equal(bm[key][:, i], c[key][:, b])
    for i, name in enumerate(lay.joint_names):
        np.testing.assert_array_equal(
            bm["joint_pos"][:, i], c["joint_pos"][:, lib.joint_names.index(name)]
        )
        np.testing.assert_array_equal(
            bm["joint_vel"][:, i], c["joint_vel"][:, lib.joint_names.index(name)]
        )

    # Read back: with the names the file carries, and without them (as the consumers' own
    # converters write files), where the layout is detected; or named by a flag.
    unnamed = tmp_path / f"{layout}_unnamed.npz"
    np.savez(unnamed, **{k: v for k, v in bm.items() if not k.endswith("_names")})
    for path, flag in ((out, None), (unnamed, None), (unnamed, layout)):
        back = read_trajectory(path, layout=flag)
        assert back.source_format == f"npz ({layout} layout)"
        np.testing.assert_allclose(back.joint_pos, c["joint_pos"], atol=1e-6)
        np.testing.assert_allclose(back.root_pos, c["root_pos"], atol=1e-6)
        np.testing.assert_allclose(back.root_quat, c["root_quat"], atol=1e-6)
    other = "beyondmimic" if layout == "mjlab" else "mjlab"
    with pytest.raises(
        TrajectoryFileError, match="not the 'beyondmimic' layout|not the 'mjlab' layout"
    ):
        read_trajectory(out, layout=other)
    r = runner.invoke(
        app, ["import-motion", str(unnamed), "-o", str(tmp_path / "back.h5"), "--json"]
    )
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["clips"][0]["source_format"] == f"npz ({layout} layout)"


def test_export_resamples_to_the_requested_rate(library, tmp_path):
    r = runner.invoke(
        app,
        [
            "export-motion",
            str(library),
            "--clip",
            "walk_gmr",
            "-o",
            str(tmp_path / "m.npz"),
            "--fps",
            "25",
        ],
    )
    assert r.exit_code == 0, r.output
    lib = MotionLibrary.open(library)
    with np.load(tmp_path / "m.npz") as f:
        assert float(f["fps"][0]) == 25.0
        assert abs(len(f["joint_pos"]) - lib.clip("walk_gmr").length / 2) <= 1


def test_unknown_layout_without_names_is_refused(tmp_path):
    T = 10
    quat = np.tile([1.0, 0, 0, 0], (T, 30, 1))
    bad = tmp_path / "bad.npz"
    rng = np.random.default_rng(0)
    np.savez(
        bad,
        fps=np.array([50.0]),
        joint_pos=rng.normal(size=(T, 29)),
        joint_vel=np.zeros((T, 29)),
        body_pos_w=rng.normal(size=(T, 30, 3)),
        body_quat_w=quat,
    )
    with pytest.raises(TrajectoryFileError, match="no known layout reproduces"):
        read_trajectory(bad)
    np.savez(
        bad,
        fps=np.array([50.0]),
        joint_pos=np.zeros((T, 29)),
        body_pos_w=np.zeros((T, 12, 3)),
        body_quat_w=np.tile([1.0, 0, 0, 0], (T, 12, 1)),
    )
    with pytest.raises(TrajectoryFileError, match="12 bodies and no body_names"):
        read_trajectory(bad)
    r = runner.invoke(
        app,
        [
            "export-motion",
            str(bad),
            "--clip",
            "x",
            "-o",
            str(tmp_path / "o.npz"),
            "--format",
            "isaacgym",
        ],
    )
    assert r.exit_code == 2 and "--format must be one of mjlab, beyondmimic" in r.output


def _tree(model):
    """Our G1 model's tree restricted to bodies with a joint (the fixed-joint links are merged into
    their parents by both consumers' importers): children of each body, in model order."""
    keep = [b for b in range(1, model.nbody) if model.body_jntnum[b] > 0]
    children = {b: [] for b in keep}
    for b in keep[1:]:
        p = model.body_parentid[b]
        while p not in children:  # a jointed body under a fixed link hangs on that link's parent
            p = model.body_parentid[p]
        children[p].append(b)
    return keep[0], children


def test_layout_orders_follow_from_the_kinematic_tree():
    """mjlab's order is MuJoCo's depth-first body order of its G1; BeyondMimic's is Isaac Lab's
    breadth-first articulation order (children in URDF order). Derive both from our model."""
    from collections import deque

    from stubborn.motionlib.robot import build_mj_model

    model = build_mj_model()
    root, children = _tree(model)

    def name(b):
        return model.body(b).name

    def joint(b):
        return model.joint(model.body_jntadr[b]).name

    dfs, stack = [], [root]
    while stack:
        b = stack.pop()
        dfs.append(b)
        stack.extend(reversed(children[b]))
    bfs, queue = [], deque([root])
    while queue:
        b = queue.popleft()
        bfs.append(b)
        queue.extend(children[b])
    layouts = motion_layouts()
    for lay, order in ((layouts["mjlab"], dfs), (layouts["beyondmimic"], bfs)):
        assert list(lay.body_names) == [name(b) for b in order]
        assert list(lay.joint_names) == [joint(b) for b in order[1:]]  # root: free joint
        assert set(lay.tracked_bodies) <= set(lay.body_names) and len(lay.tracked_bodies) == 14
        assert lay.anchor_body in lay.tracked_bodies
    assert list(layouts["mjlab"].joint_names) == list(load_robot_config().joint_names)  # Unitree's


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
    assert (
        runner.invoke(
            app, ["import-motion", str(d / "walk_gmr.pkl"), "-o", str(lib_path)]
        ).exit_code
        == 0
    )
    r = runner.invoke(app, ["inspect-motion", str(lib_path)])
    assert r.exit_code == 0 and "walk_gmr" in r.output and "1 clips" in r.output
    r = runner.invoke(app, ["inspect-motion", str(lib_path), "--json"])
    s = json.loads(r.output)
    assert s["num_clips"] == 1 and s["clips"][0]["frames"] > 90
    assert (
        s["runs"][0]["command"] == "import-motion" and s["runs"][0]["config"]["library_fps"] == 50.0
    )
    assert s["clips"][0]["root_travel_m"] == pytest.approx(1.0, abs=0.1)
    assert s["clips"][0]["max_joint_speed"] == pytest.approx(0.2 * 2 * np.pi, rel=0.05)
    r = runner.invoke(
        app,
        [
            "inspect-motion",
            str(lib_path),
            "--clip",
            "walk_gmr",
            "--plot",
            str(d / "p.png"),
            "--render",
            str(d / "r.gif"),
            "--seconds",
            "0.5",
        ],
    )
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
    assert (
        runner.invoke(
            app, ["import-motion", str(d / "walk_gmr.pkl"), "-o", str(d / "l.h5")]
        ).exit_code
        == 0
    )
    r = runner.invoke(app, ["inspect-motion", str(d / "l.h5"), "--clip", "nope"])
    assert r.exit_code == 2 and "no clip named 'nope'" in r.output
