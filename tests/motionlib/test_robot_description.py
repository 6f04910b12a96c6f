"""STUBBORN_G1_DESCRIPTION: the G1 description folder in place of the installed example-robot-data."""

from __future__ import annotations

import pytest

from stubborn.motionlib.robot import example_robot_data_share
from stubborn.motionlib.robot.config import DESCRIPTION_ENV, urdf_path

RELPATH = "robots/g1_description/urdf/g1_29dof_rev_1_0.urdf"


def test_description_folder_replaces_example_robot_data(tmp_path, monkeypatch):
    installed = example_robot_data_share() / RELPATH
    monkeypatch.delenv(DESCRIPTION_ENV, raising=False)
    assert urdf_path(RELPATH) == installed
    folder = tmp_path / "g1_description"
    (folder / "urdf").mkdir(parents=True)
    (folder / "urdf" / installed.name).write_bytes(installed.read_bytes())
    monkeypatch.setenv(DESCRIPTION_ENV, str(folder))
    assert urdf_path(RELPATH) == folder / "urdf" / installed.name


def test_description_folder_without_the_urdf_is_named(tmp_path, monkeypatch):
    monkeypatch.setenv(DESCRIPTION_ENV, str(tmp_path))
    with pytest.raises(
        FileNotFoundError, match=f"{DESCRIPTION_ENV}={tmp_path}: .*g1_29dof_rev_1_0.urdf is missing"
    ):
        urdf_path(RELPATH)
