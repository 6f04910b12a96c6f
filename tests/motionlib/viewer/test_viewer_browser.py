"""The viewer in a real headless browser (Debian's Chromium, WebGL on SwiftShader): the page
loads with no network, connects to the server, and draws the robot. Skipped without chromium
(`apt-get install -y chromium` as root; .ci/run installs it)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from stubborn.motionlib.viewer import LibrarySource, ViewerApp, free_port
from tests.fixtures import viewer as V
from tests.fixtures.browser import Browser, find_chromium

pytestmark = pytest.mark.skipif(find_chromium() is None, reason="no chromium on PATH")


def test_browser_draws_the_robot(tmp_path):
    library = V.write_viewer_library(tmp_path / "lib.h5")
    app = ViewerApp([LibrarySource(library)], port=free_port("127.0.0.1"), clip="knees")
    try:
        with Browser(1200, 800, timeout=60) as b:
            b.open(app.url)
            deadline = time.monotonic() + 60
            while not app.server.get_clients() and time.monotonic() < deadline:
                time.sleep(0.2)
            assert app.server.get_clients(), "the page never connected to the server"
            assert b.wait_canvas(120), "the 3D view never faded in"
            time.sleep(2)
            shown = b.screenshot(tmp_path / "robot.png").astype(float)
            app.scene.set_robot_visible(False)
            time.sleep(3)
            hidden = b.screenshot(tmp_path / "hidden.png").astype(float)
    finally:
        app.stop()
    view = slice(0, 800), slice(0, 800)  # the 3D view, left of the control panel
    assert shown[view].std() > 10.0  # not a blank canvas
    # the robot: what disappears with it, a region of its grey and dark meshes
    changed = np.abs(shown[view] - hidden[view]).max(axis=-1) > 40
    assert changed.sum() > 2000, f"only {changed.sum()} pixels belong to the robot"
    ys, xs = np.nonzero(changed)
    assert ys.max() - ys.min() > 100  # a standing figure, not a speck
