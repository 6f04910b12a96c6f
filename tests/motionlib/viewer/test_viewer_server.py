"""The viewer's server on a free port: the page viser serves (bundled, offline), and what the
GUI and scene hold, read through viser's handles: the clip list, the eval columns, the shown
frame's body poses, the skeleton, the boxes, the plots and the worst windows."""

from __future__ import annotations

import json
import re
import socket
import urllib.request

import h5py
import numpy as np
import pytest

from stubborn.motionlib.viewer import LibrarySource, PortInUse, ViewerApp, free_port, load_eval
from tests.fixtures import viewer as V


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    return V.write_viewer_library(tmp_path_factory.mktemp("viewer") / "lib.h5")


@pytest.fixture
def app(library, tmp_path):
    report = tmp_path / "eval.json"
    report.write_text(json.dumps(V.eval_report(library)))
    app = ViewerApp([LibrarySource(library)], [load_eval(report)], port=free_port("127.0.0.1"))
    yield app
    app.stop()


def test_page_is_served_from_the_bundled_client(app):
    with urllib.request.urlopen(app.url, timeout=10) as r:
        html = r.read().decode()
    assert r.status == 200 and "Viser client" in html
    # one self-contained page: no script, style or font fetched from elsewhere
    assert not re.search(r"<(script|link)[^>]+(src|href)=\"https?://", html)


def test_clip_list_sorts_and_flags(app):
    # "box" stores keypoint error 90 mm (over the 75 mm target), "glide" failed in the eval
    assert set(app.picker.options) == {"knees", "glide", "box"}
    assert app.sorted_keys("kp")[0] == "box"
    assert app.flags(app.by_key["box"]) == ["kp"]
    assert app.flags(app.by_key["glide"]) == ["MPBPE", "MPJPE", "failed"]
    assert app.sorted_keys("failed")[0] == "glide"
    assert app.sorted_keys("flagged", flagged_only=True) == ["glide", "box"]
    app.sort_list("MPBPE")
    assert app.picker.options[0] == "glide"
    table = app.table.content
    assert "| `glide` |" in table.replace("⚠ ", "")
    assert "**250.0**" in table and "**90.0**" in table and "**no**" in table


def test_selected_clip_is_drawn_from_the_stored_frames(app, library):
    app.select("box", frame=70)
    clip = app.clip
    with h5py.File(library) as h:
        start = int(h["clips/start"][list(h["clips/name"].asstr()[...]).index("box")])
        stored = h["frames/body_pos_w"][start + 70]
    np.testing.assert_allclose(app.scene.bodies[0].position, stored[0], atol=1e-6)
    np.testing.assert_allclose(np.array([b.position for b in app.scene.bodies]), stored, atol=1e-6)
    assert len(app.scene.boxes) == 1
    np.testing.assert_allclose(app.scene.boxes[0].dimensions, (1.0, 1.0, V.BOX_TOP))
    # the skeleton: bones between the keypoints, at this frame's keypoints
    assert app.scene.skeleton is not None and len(app.scene.joints.points) == len(V.NAMES)
    assert "frame 70 / 99" in app.clock.content and "penetration 27.0" in app.clock.content
    # the plots: time axis in the clip's seconds, the figure, and the "now" spike at frame 70
    t, pen, target, worst, now = app.plots["penetration_mm"].data
    assert t[-1] == pytest.approx(99 / V.FPS) and pen[70] == pytest.approx(27.0, abs=0.1)
    assert np.flatnonzero(now).tolist() == [70] and worst[70] > 0
    # worst windows: buttons that jump there
    assert clip.windows[0].metric == "penetration_mm"
    labels = [b.label for b in app.worst_buttons]
    assert labels[0].startswith("penetration") and "x target" in labels[0]


def test_timeline_steps_in_the_clips_time(app):
    app.select("knees")
    app.step("+1 s")
    assert app.frame == 50 and app.slider.value == 50
    app.step("-1")
    assert app.frame == 49
    app.seek(10_000)
    assert app.frame == 99
    app.play()
    assert app.playing and app.frame == 0  # from the end, play starts over
    app.pause()
    assert not app.playing and app.play_button.label == "Play"


def test_port_in_use_names_a_free_one(library):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(PortInUse, match=rf"port {port} on 127.0.0.1 is in use.*try --port \d+"):
            ViewerApp([LibrarySource(library)], port=port)


def test_several_libraries_and_an_eval_of_one(library, tmp_path):
    import shutil

    other = tmp_path / "b" / "lib.h5"
    other.parent.mkdir()
    shutil.copy(library, other)
    report = tmp_path / "eval.json"
    report.write_text(json.dumps(V.eval_report(str(other))))
    app = ViewerApp(
        [LibrarySource(library), LibrarySource(other)],
        [load_eval(report)],
        port=free_port("127.0.0.1"),
    )
    try:
        assert len(app.entries) == 6 and "lib#2/glide" in app.by_key
        # the report names the second library: its rows go there only
        assert app.by_key["lib#2/glide"].eval["success"] is False
        assert app.by_key["lib#1/glide"].eval == {}
        app.select("lib#2/box", frame=3)
        assert app.clip.key == "lib#2/box" and len(app.scene.boxes) == 1
    finally:
        app.stop()
