"""`stubborn train` and `stubborn eval` import nothing of the retargeter's IK stack.

The GPU machine gets only what training needs (benchmarks/gpu_bundle.py): pin, placo and mink are
not there, nor example-robot-data, whose G1 description comes through STUBBORN_G1_DESCRIPTION.
Both commands run here in a fresh interpreter, with the description given that way; what they
imported is read from its sys.modules.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from stubborn.motionlib.robot import example_robot_data_share

REPO = Path(__file__).resolve().parents[2]
FORBIDDEN = ("pin", "pinocchio", "placo", "mink", "daqp", "qpsolvers")

SCRIPT = """
import json, sys
from pathlib import Path
from typer.testing import CliRunner
from stubborn.cli.main import app
from tests.fixtures.libraries import write_library
from tests.fixtures.training import tiny_train_args

tmp = Path(sys.argv[1])
lib = str(write_library(tmp / "lib.h5", [("walk", 30, 0.4)]))
cli = CliRunner()
train = cli.invoke(app, tiny_train_args(lib, tmp / "run") + ["--backend", "cpu"])
ckpt = sorted((tmp / "run").glob("model_*.pt"))[-1]
evaluation = cli.invoke(app, ["eval", str(ckpt), "--motions", lib, "--json"])
from stubborn.motionlib.robot import load_robot_config
print(json.dumps({
    "exit": [train.exit_code, evaluation.exit_code],
    "output": train.output[-2000:] + evaluation.output[-2000:],
    "urdf": str(load_robot_config().urdf_path),
    "modules": sorted({m.split(".")[0] for m in sys.modules}),
}))
"""


def test_train_and_eval_import_no_ik_libraries(tmp_path):
    description = example_robot_data_share() / "robots" / "g1_description"
    env = {**os.environ, "STUBBORN_G1_DESCRIPTION": str(description), "OMP_NUM_THREADS": "1"}
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT, str(tmp_path)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["exit"] == [0, 0], result["output"]
    assert result["urdf"].startswith(str(description))
    assert "mujoco" in result["modules"] and "rsl_rl" in result["modules"]  # it did run
    assert [m for m in FORBIDDEN if m in result["modules"]] == []
