"""`stubborn view`: bad input is one clear message and exit code 2; a good one prints the URL."""

from __future__ import annotations

import json
import socket

import pytest
from typer.testing import CliRunner

from stubborn.cli.main import app
from stubborn.motionlib.viewer import ViewerApp, free_port
from tests.fixtures import viewer as V


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    return V.write_viewer_library(tmp_path_factory.mktemp("view") / "lib.h5")


def run(*args):
    return CliRunner().invoke(app, ["view", *map(str, args)])


def test_serves_and_prints_the_url_on_stderr(library, tmp_path, monkeypatch):
    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(ViewerApp, "wait", interrupted)
    report = tmp_path / "eval.json"
    report.write_text(json.dumps(V.eval_report(library)))
    port = free_port("127.0.0.1")
    result = run(library, "--port", port, "--eval", report, "--clip", "box")
    assert result.exit_code == 0, result.output
    assert f"open http://127.0.0.1:{port}" in result.stderr
    assert f"ssh -L {port}:localhost:{port}" in result.stderr
    assert "1 library, 3 clips, 300 frames" in result.stderr
    assert "viser" not in result.stdout  # viser's banner goes to stderr too


@pytest.mark.parametrize(
    "make, args, message",
    [
        (lambda p: p / "missing.h5", (), "no such file"),
        (lambda p: (p / "text.h5").write_text("hello") and p / "text.h5", (), "not an HDF5 file"),
        (None, ("--clip", "nope"), "no clip named 'nope'"),
        (None, ("--eval", "{tmp}/missing.json"), "no such evaluation report"),
        (None, ("--eval", "{tmp}/bad.json"), "not a JSON file"),
        (None, ("--eval", "{tmp}/other.json"), "not a `stubborn eval --json` report"),
    ],
)
def test_bad_input_exits_2(library, tmp_path, make, args, message):
    (tmp_path / "bad.json").write_text("{nope")
    (tmp_path / "other.json").write_text(json.dumps({"clips": [{"name": "x"}]}))
    path = make(tmp_path) if make else library
    args = [a.format(tmp=tmp_path) for a in args]
    result = run(path, "--port", free_port("127.0.0.1"), *args)
    assert result.exit_code == 2, result.output
    assert message in result.stderr and "Traceback" not in result.output


def test_port_in_use_says_so_and_suggests_a_free_one(library):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        result = run(library, "--port", port)
    assert result.exit_code == 2
    assert f"port {port} on 127.0.0.1 is in use" in result.stderr
    suggested = int(result.stderr.split("try --port ")[1].split()[0])
    with socket.socket() as s:
        s.bind(("127.0.0.1", suggested))  # free indeed
