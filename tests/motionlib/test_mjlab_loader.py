"""An exported motion file as mjlab's real tracking-task loader reads it.

mjlab pins other mujoco and rsl-rl-lib versions than Stubborn, so it lives in its own virtual
environment; this test runs `tests/motionlib/mjlab_side.py` with that environment's Python, named by
STUBBORN_MJLAB_PYTHON, and is skipped without it. Set-up (any folder outside the repository):

    python3 -m venv mjlab-venv && mjlab-venv/bin/pip install torch==2.13.0 \
        && mjlab-venv/bin/pip install mjlab==1.6.0 -c <(echo torch==2.13.0)
    STUBBORN_MJLAB_PYTHON=$PWD/mjlab-venv/bin/python python -m pytest tests/motionlib/test_mjlab_loader.py -s

(The constraint keeps the CPU torch: without it pip resolves one of mjlab's dependencies to a newer
torch and downloads a CUDA build.) STUBBORN_MJLAB_LIBRARY=LIB.h5 (optional) checks the first clip
of that library as well.
"""

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from stubborn.motionlib.interop import export_motion, motion_layouts
from stubborn.motionlib.library import LibraryWriter, MotionLibrary
from tests.fixtures.trajectories import walk_trajectory

MJLAB_PYTHON = os.environ.get("STUBBORN_MJLAB_PYTHON", "")
TOL_M = 1e-5


def _mjlab_available() -> bool:
    if not MJLAB_PYTHON or not Path(MJLAB_PYTHON).exists():
        return False
    probe = subprocess.run([MJLAB_PYTHON, "-c", "import mjlab"], capture_output=True)
    return probe.returncode == 0


pytestmark = pytest.mark.skipif(
    not _mjlab_available(), reason="set STUBBORN_MJLAB_PYTHON to a Python with mjlab installed"
)


def _read_with_mjlab(motion: Path, out: Path) -> dict:
    script = Path(__file__).with_name("mjlab_side.py")
    run = subprocess.run(
        [MJLAB_PYTHON, str(script), str(motion), str(out)],
        capture_output=True,
        text=True,
        cwd=out.parent,
        timeout=600,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    with np.load(out) as d:
        return {k: d[k] for k in d.files}


def _libraries(tmp_path) -> list[tuple[Path, str]]:
    lib = tmp_path / "walk.h5"
    with LibraryWriter(lib, fps=50.0) as w:
        w.add(walk_trajectory("walk", seconds=3.0))
    libs = [(lib, "walk")]
    extra = os.environ.get("STUBBORN_MJLAB_LIBRARY")
    if extra:
        libs.append((Path(extra), MotionLibrary.open(extra, fields=()).clips[0].name))
    return libs


def test_mjlab_motion_loader_reads_every_tracked_body(tmp_path):
    for lib_path, clip in _libraries(tmp_path):
        lib = MotionLibrary.open(lib_path)
        ours = lib.clip_fields(clip)
        got = _read_with_mjlab(
            export_motion(lib, clip, tmp_path / f"{clip}.npz", "mjlab"),
            tmp_path / f"{clip}_mjlab.npz",
        )
        names = [str(n) for n in got["body_names"]]
        assert names == list(motion_layouts()["mjlab"].tracked_bodies)
        cols = [lib.body_names.index(n) for n in names]
        pos_err = np.abs(got["body_pos_w"] - ours["body_pos_w"][:, cols]).max(axis=(0, 2))
        quat_err = np.abs(got["body_quat_w"] - ours["body_quat_w"][:, cols]).max(axis=(0, 2))
        fk_err = np.linalg.norm(got["fk_pos_w"] - got["body_pos_w"], axis=-1).max(axis=0)
        print(
            f"\n{lib_path.name}:{clip}, {len(ours['joint_pos'])} frames: max |error| per tracked "
            "body, mjlab's MotionLoader vs the library (m), and mjlab's own G1 FK vs the file (m)"
        )
        for n, e, q, k in zip(names, pos_err, quat_err, fk_err):
            print(f"  {n:26s} pos {e:.2e}  quat {q:.2e}  mjlab-fk {k:.2e}")
        assert (pos_err < TOL_M).all() and (quat_err < TOL_M).all()
        # mjlab's joint_pos columns are its robot's joints, which are Unitree's order.
        joint_cols = [lib.joint_names.index(str(n)) for n in got["joint_names"]]
        np.testing.assert_allclose(got["joint_pos"], ours["joint_pos"][:, joint_cols], atol=TOL_M)
        # mjlab's own G1 posed by the file's root and joints puts the bodies where the file does:
        # same kinematics as our model (URDF and MJCF of the same robot).
        assert (fk_err < 1e-4).all()


def test_beyondmimic_layout_is_not_what_mjlab_reads(tmp_path):
    """Negative control: the same check fails for the other consumer's layout."""
    lib_path, clip = _libraries(tmp_path)[0]
    lib = MotionLibrary.open(lib_path)
    got = _read_with_mjlab(
        export_motion(lib, clip, tmp_path / "bm.npz", "beyondmimic"), tmp_path / "bm_mjlab.npz"
    )
    cols = [lib.body_names.index(str(n)) for n in got["body_names"]]
    err = np.abs(got["body_pos_w"] - lib.clip_fields(clip)["body_pos_w"][:, cols]).max()
    assert err > 0.05
