"""Choosing the physics backend: --backend, auto, and the CPU install without MuJoCo Warp."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.trainer.config import TrainCfg
from stubborn.trainer.physics import available_cores, resolve_backend


def test_auto_is_cpu_off_cuda_and_names_are_checked(monkeypatch):
    assert resolve_backend("auto", "cpu") == "cpu"
    assert resolve_backend("cpu", "cuda") == "cpu"
    assert resolve_backend("warp", "cpu") == "warp"
    with pytest.raises(ValueError, match="auto, cpu, warp"):
        resolve_backend("gpu", "cpu")
    monkeypatch.setitem(sys.modules, "mujoco_warp", None)  # the CPU install
    with pytest.warns(UserWarning, match="gpu"):
        assert resolve_backend("auto", "cuda") == "cpu"
    assert available_cores() >= 1


def test_config_and_cli_refuse_unknown_backends(tmp_path):
    cfg = TrainCfg(motions="x.h5")
    cfg.env.backend = "gpu"
    with pytest.raises(ValueError, match="env.backend"):
        cfg.validate()
    result = CliRunner().invoke(
        app, ["train", "--motions", str(tmp_path / "x.h5"), "--backend", "gpu"]
    )
    assert result.exit_code == 2 and "--backend" in result.output


def test_the_package_imports_without_mujoco_warp():
    code = (
        "import sys; sys.modules['mujoco_warp'] = None; sys.modules['warp'] = None\n"
        "import stubborn.trainer.train, stubborn.trainer.env, stubborn.cli.main\n"
        "print('imported')\n"
        "try:\n"
        "    import stubborn.trainer.physics.warp\n"
        "except ImportError as exc:\n"
        "    print(exc)\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("imported")
    assert 'pip install -e ".[gpu]"' in result.stdout  # the backend says how to get MuJoCo Warp
