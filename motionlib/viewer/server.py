"""The viewer: a viser server with the clip list, the 3D scene, the timeline and the per-frame
quality plots of the selected clip.

Control panel, top to bottom: the libraries; "Clips" (sort by any stored quality figure or eval
metric, flagged clips marked, a table of the first rows, the clip picker, previous/next in the
sorted order); "Timeline" (play/pause, speed, frame slider, step by frame and by second, in the
library's real time); "Per-frame quality" (keypoint error, foot slide, penetration, their targets
and worst windows shaded); "Worst seconds" (one button per worst window: jumps there); "Display".

Threads: viser runs GUI callbacks in its own threads and a playback thread advances the frame;
one lock serialises every change of the shown clip and frame.
"""

from __future__ import annotations

import contextlib
import errno
import socket
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
import viser

from .. import quat as Q
from .metrics import LABELS, METRICS, FrameMetricParams, downsample_max
from .scene import RobotScene
from .source import ClipEntry, ClipFrames, LibrarySource, clip_entries
from .targets import Column, Targets, load_targets

SPEEDS = ("0.1x", "0.25x", "0.5x", "1x", "2x", "4x")
_COLOURS = {"keypoint_err_mm": "#1f77b4", "foot_slide_cm_s": "#2ca02c", "penetration_mm": "#9467bd"}


@dataclass(frozen=True)
class ViewerConfig:
    """Playback and layout settings of the viewer."""

    draw_rate: float = 30.0  # Hz, frames drawn per second while playing (at most the clip's rate)
    plot_points: int = 1500  # per-frame plots keep each bin's maximum beyond this many points
    plot_refresh: float = 1.0  # s between updates of the plots' "now" marker while playing
    list_rows: int = 30  # rows of the clip table (the picker holds every clip)
    opacity: float = 0.8  # robot mesh opacity: the source skeleton shows through
    camera_distance: float = 2.6  # m from the pelvis, three-quarter view from the front left


class PortInUse(ValueError):
    """The port is taken; the message names a free one."""


def check_port(host: str, port: int) -> None:
    """Refuse a port another program listens on, suggesting a free one (viser itself would
    silently take the next one, and the printed URL would be wrong)."""
    with _socket() as s:
        try:
            s.bind((host, port))
            return
        except OSError as exc:
            if exc.errno not in (errno.EADDRINUSE, errno.EACCES):
                raise ValueError(
                    f"--host {host} --port {port}: cannot listen there ({exc})"
                ) from None
    raise PortInUse(
        f"port {port} on {host} is in use (another `stubborn view`?); try --port {free_port(host, port)}"
    )


def free_port(host: str, after: int = 8080) -> int:
    """The first free port after `after` (an ephemeral one if the next 100 are taken)."""
    for port in [*range(after + 1, min(after + 101, 65536)), 0]:
        with _socket() as s:
            try:
                s.bind((host, port))
                return s.getsockname()[1]
            except OSError:
                continue
    raise ValueError(f"no free port on {host}")


def _socket() -> socket.socket:
    # SO_REUSEADDR as asyncio's server (viser's) binds: a port left in TIME_WAIT by a server that
    # just stopped is free to it, only a listening one is not
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    return s


class ViewerApp:
    """The viewer of `sources` (opened libraries) with eval rows `evals` ((library, rows) pairs
    from source.load_eval), served on host:port."""

    def __init__(
        self,
        sources: list[LibrarySource],
        evals: list[tuple[str, dict]] = (),
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        clip: str | None = None,
        targets: Targets | None = None,
        params: FrameMetricParams | None = None,
        config: ViewerConfig | None = None,
    ):
        self.sources = sources
        self.targets = targets or load_targets()
        self.params, self.config = params or FrameMetricParams(), config or ViewerConfig()
        config = self.config
        self.entries = clip_entries(sources, list(evals))
        self.by_key = {e.key: e for e in self.entries}
        if not self.entries:
            raise ValueError(f"{sources[0].path}: the library holds no clips")
        if clip is not None and clip not in self.by_key:
            # the library's own message: names the file and its clips
            sources[0].lib.clip(clip)
        self.columns: list[Column] = [
            c for c in self.targets.clip if any(c.key in e.quality for e in self.entries)
        ]
        self.eval_columns = (
            [c for c in self.targets.eval if any(c.key in e.eval for e in self.entries)]
            if any(e.eval for e in self.entries)
            else []
        )
        check_port(host, port)
        with contextlib.redirect_stdout(sys.stderr):  # viser's banner: stdout is for results
            self.server = viser.ViserServer(host=host, port=port, label="Stubborn", verbose=False)
        self.host, self.port = host, self.server.get_port()
        self._lock = threading.RLock()
        self.entry: ClipEntry | None = None
        self.clip: ClipFrames | None = None
        self.frame = 0
        self.playing = False
        self.speed = 1.0
        self._anchor = (0.0, 0)  # (wall time, frame) playback started from
        self._last_plot = 0.0
        self._pelvis = np.zeros(3)
        self.scene = RobotScene(self.server, config.opacity)
        self._build_gui()
        self.server.on_client_connect(self._on_connect)
        self.select(clip or self.sorted_keys()[0])
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._playback, daemon=True)
        self._thread.start()

    # -- clip list --------------------------------------------------------------------------
    def value(self, entry: ClipEntry, column: Column):
        return (entry.eval if column in self.eval_columns else entry.quality).get(column.key)

    def flags(self, entry: ClipEntry) -> list[str]:
        """Labels of the figures of `entry` over their targets (eval `success` false included)."""
        out = [c.label for c in (*self.columns, *self.eval_columns) if c.over(self.value(entry, c))]
        if entry.eval and not entry.eval.get("success", True):
            out.append("failed")
        return out

    def sorted_keys(self, sort_by: str | None = None, flagged_only: bool = False) -> list[str]:
        """Clip keys in the list's order: by a column label (largest first; "clip" by name,
        "failed" failed first), flagged first by default."""
        sort_by = sort_by or (self.sort.value if hasattr(self, "sort") else "flagged")
        entries = [e for e in self.entries if self.flags(e) or not flagged_only]
        cols = {c.label: c for c in (*self.columns, *self.eval_columns)}
        if sort_by == "clip":
            entries.sort(key=lambda e: e.key)
        elif sort_by in cols:

            def figure(e):
                v = self.value(e, cols[sort_by])
                return -np.inf if v is None or np.isnan(float(v)) else float(v)

            entries.sort(key=figure, reverse=True)
        elif sort_by == "failed":
            entries.sort(key=lambda e: (bool(e.eval.get("success", True)), e.key))
        else:  # flagged: most figures over target first
            entries.sort(key=lambda e: (-len(self.flags(e)), e.key))
        return [e.key for e in entries]

    def table_markdown(self, keys: list[str]) -> str:
        """The first rows of the list; columns that are zero for every clip are left out (the
        panel is narrow), as their targets are met."""
        cols = [
            c
            for c in (*self.columns, *self.eval_columns)
            if any(float(self.value(e, c) or 0.0) != 0.0 for e in self.entries)
        ]
        head = ["", "clip", *(c.label for c in cols)] + (["ok"] if self.eval_columns else [])
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for key in keys[: self.config.list_rows]:
            e = self.by_key[key]
            cells = ["▶" if e is self.entry else ("⚠" if self.flags(e) else "")]
            cells.append(f"`{key}`")
            for c in cols:
                v = self.value(e, c)
                text = "-" if v is None else f"{float(v):.1f}"
                cells.append(f"**{text}**" if c.over(v) else text)
            if self.eval_columns:
                cells.append("-" if not e.eval else ("yes" if e.eval.get("success") else "**no**"))
            lines.append("| " + " | ".join(cells) + " |")
        if len(keys) > self.config.list_rows:
            lines.append(f"\n{len(keys) - self.config.list_rows} more in the picker below")
        targets = ", ".join(
            f"{c.label} {c.max:g} {c.unit}" for c in (*self.columns, *self.eval_columns)
        )
        return "\n".join(lines) + f"\n\nBold: over target ({targets})."

    # -- GUI ----------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large")  # room for the clip table
        flagged = sum(bool(self.flags(e)) for e in self.entries)
        libs = ", ".join(f"`{s.path.name}`" for s in self.sources)
        frames = sum(e.frames for e in self.entries)
        minutes = sum(e.frames / e.fps for e in self.entries) / 60
        gui.add_markdown(
            f"{libs}: {len(self.entries)} clips, {frames:,} frames ({minutes:.1f} min); "
            f"**{flagged} flagged** (a figure over its target)"
        )
        with gui.add_folder("Clips"):
            options = ["flagged", *(c.label for c in (*self.columns, *self.eval_columns))]
            options += ["failed"] if self.eval_columns else []
            self.sort = gui.add_dropdown(
                "Sort by", options=[*options, "clip"], initial_value="flagged"
            )
            self.flagged_only = gui.add_checkbox("Flagged only", False)
            self.table = gui.add_markdown("")
            self.picker = gui.add_dropdown("Clip", options=self.sorted_keys())
            self.prev_next = gui.add_button_group("Sorted list", options=("◀ previous", "next ▶"))
        with gui.add_folder("Timeline"):
            self.clock = gui.add_markdown("")
            self.play_button = gui.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.speed_pick = gui.add_dropdown("Speed", options=SPEEDS, initial_value="1x")
            self.slider = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
            self.steps = gui.add_button_group("Step", options=("-1 s", "-1", "+1", "+1 s"))
        self.quality_folder = gui.add_folder("Per-frame quality")
        self.plots = dict.fromkeys(METRICS)
        self.worst_folder = gui.add_folder("Worst seconds")
        self.worst_buttons: list = []
        with gui.add_folder("Display", expand_by_default=False):
            self.opacity = gui.add_slider(
                "Robot opacity", min=0.1, max=1.0, step=0.05, initial_value=self.config.opacity
            )
            self.show_skeleton = gui.add_checkbox("Source skeleton", True)
            self.follow = gui.add_checkbox("Camera follows the robot", True)
        self._wire()

    def _wire(self) -> None:
        def user(fn):  # only changes made in a browser: code setting a value calls back too
            return lambda event: None if event.client is None else fn(event.target.value)

        self.sort.on_update(user(lambda v: self.sort_list(v, self.flagged_only.value)))
        self.flagged_only.on_update(user(lambda v: self.sort_list(self.sort.value, v)))
        self.picker.on_update(user(self.select))
        self.prev_next.on_click(
            lambda e: self.step_clip(1 if e.target.value.startswith("next") else -1)
        )
        self.play_button.on_click(lambda _: self.pause() if self.playing else self.play())
        self.speed_pick.on_update(user(lambda v: self.set_speed(float(v.rstrip("x")))))
        self.slider.on_update(user(lambda v: self.seek(int(v))))
        self.steps.on_click(lambda e: self.step(e.target.value))
        self.opacity.on_update(lambda e: self.scene.set_opacity(float(e.target.value)))
        self.show_skeleton.on_update(lambda e: self._draw())

    def sort_list(self, sort_by: str, flagged_only: bool = False) -> None:
        """Order the clip table and picker by a column label (see sorted_keys)."""
        self.sort.value, self.flagged_only.value = sort_by, flagged_only
        self._refresh_list()

    def _refresh_list(self) -> None:
        keys = self.sorted_keys(self.sort.value, self.flagged_only.value)
        self.table.content = self.table_markdown(keys)
        if keys:
            self.picker.options = keys
            if self.entry is not None and self.entry.key in keys:
                self.picker.value = self.entry.key

    def step_clip(self, direction: int) -> None:
        keys = self.sorted_keys(self.sort.value, self.flagged_only.value)
        i = keys.index(self.entry.key) if self.entry.key in keys else -1
        self.select(keys[(i + direction) % len(keys)])

    # -- the shown clip and frame -----------------------------------------------------------
    def select(self, key: str, frame: int = 0) -> None:
        entry = self.by_key[key]
        clip = self.sources[entry.library].read(entry.name, key, self.params, self.targets.frame)
        with self._lock:
            self.entry, self.clip = entry, clip
            self.frame = min(max(frame, 0), clip.num_frames - 1)
            self._anchor = (time.monotonic(), self.frame)
            self.scene.set_clip(clip.keypoint_names, clip.keypoints is not None, clip.boxes)
            self.slider.max = max(clip.num_frames - 1, 1)
            self.slider.value = self.frame
            self.picker.value = key
            self._refresh_list()
            self._build_plots()
            self._build_worst()
            self._draw()
            self._aim_cameras()

    def seek(self, frame: int) -> None:
        with self._lock:
            jump = abs(frame - self.frame) > self.clip.fps  # more than a second: frame it anew
            self.frame = int(min(max(frame, 0), self.clip.num_frames - 1))
            self._anchor = (time.monotonic(), self.frame)
            self._draw()
            self._update_plots()
            if jump and self.follow.value:
                self._aim_cameras()

    def step(self, label: str) -> None:
        """A button of the Step group: "-1 s", "-1", "+1", "+1 s"."""
        sign = -1 if label.startswith("-") else 1
        n = round(self.clip.fps) if label.endswith("s") else 1
        self.pause()
        self.seek(self.frame + sign * n)

    def play(self) -> None:
        with self._lock:
            if self.frame >= self.clip.num_frames - 1:
                self.frame = 0
            self.playing = True
            self._anchor = (time.monotonic(), self.frame)
            self.play_button.label, self.play_button.icon = "Pause", viser.Icon.PLAYER_PAUSE

    def pause(self) -> None:
        with self._lock:
            self.playing = False
            self.play_button.label, self.play_button.icon = "Play", viser.Icon.PLAYER_PLAY
            self._update_plots()

    def set_speed(self, speed: float) -> None:
        with self._lock:
            self.speed = speed
            self._anchor = (time.monotonic(), self.frame)

    def _playback(self) -> None:
        while not self._stop.is_set():
            rate = min(self.config.draw_rate, self.clip.fps * max(self.speed, 1.0))
            time.sleep(1.0 / rate)
            with self._lock:
                if not self.playing:
                    continue
                t0, f0 = self._anchor
                # the clip's real time: library frames at its fps, times the speed; loops
                frame = f0 + int((time.monotonic() - t0) * self.clip.fps * self.speed)
                if frame >= self.clip.num_frames:
                    frame, self._anchor = 0, (time.monotonic(), 0)
                self.frame = frame
                self._draw()
                if time.monotonic() - self._last_plot > self.config.plot_refresh:
                    self._update_plots()

    def _draw(self) -> None:
        c, t = self.clip, self.frame
        kp = c.keypoints[t] if c.keypoints is not None and self.show_skeleton.value else None
        if self.scene.skeleton is not None:
            self.scene.skeleton.visible = self.scene.joints.visible = kp is not None
        self.scene.show(c.body_pos[t], c.body_quat[t], kp)
        self.slider.value = t
        m = c.metrics
        figures = " · ".join(
            f"{LABELS[k].split(' (')[0]} {m.get(k)[t]:.1f}"
            for k in METRICS
            if np.isfinite(m.get(k)[t])
        )
        self.clock.content = (
            f"**{c.key}** t = {t / c.fps:.2f} / {(c.num_frames - 1) / c.fps:.2f} s, "
            f"frame {t} / {c.num_frames - 1} ({c.fps:g} Hz)  \n{figures}"
        )
        self._follow(c.body_pos[t, 0])

    # -- camera -----------------------------------------------------------------------------
    def _view(self) -> tuple[np.ndarray, np.ndarray]:
        """(camera position, look-at) m: three-quarter view of the robot from its front left."""
        c, t = self.clip, self.frame
        pelvis = c.body_pos[t, 0]
        yaw = float(Q.yaw(c.body_quat[t, 0][None])[0]) + np.deg2rad(40.0)
        d = self.config.camera_distance
        look = np.array([pelvis[0], pelvis[1], max(0.6, pelvis[2])])
        return look + np.array([d * np.cos(yaw), d * np.sin(yaw), 0.9]), look

    def _aim_cameras(self) -> None:
        position, look = self._view()
        self._pelvis = self.clip.body_pos[self.frame, 0].copy()
        self.server.initial_camera.position, self.server.initial_camera.look_at = position, look
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.position, client.camera.look_at = position, look

    def _follow(self, pelvis: np.ndarray) -> None:
        """Move every camera by the pelvis' horizontal motion: the user's orbit is kept."""
        delta = np.array([*(pelvis[:2] - self._pelvis[:2]), 0.0])
        self._pelvis = pelvis.copy()
        if not self.follow.value or not np.any(delta):
            return
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.position = client.camera.position + delta
                client.camera.look_at = client.camera.look_at + delta

    def _on_connect(self, client: viser.ClientHandle) -> None:
        with self._lock:
            position, look = self._view()
            client.camera.position, client.camera.look_at = position, look

    # -- plots and worst windows ------------------------------------------------------------
    def _plot_data(self, metric: str) -> tuple[np.ndarray, ...]:
        """x (s), the figure (bin maxima; 0 where there is none, e.g. no skeleton: uPlot's scales
        break on NaN), its target, the worst windows (filled up to the top) and "now" (a spike to
        the top at the shown frame)."""
        c = self.clip
        frames, peak = downsample_max(c.metrics.get(metric), self.config.plot_points)
        peak = np.nan_to_num(peak, nan=0.0)
        target = getattr(self.targets.frame, metric)
        top = max(float(peak.max()), target) * 1.05
        worst = np.zeros(len(frames))
        for w in c.windows:
            if w.metric == metric:
                worst[(frames + 1 > w.start) & (frames < w.stop)] = top
        now = np.zeros(len(frames))
        now[max(np.searchsorted(frames, self.frame, side="right") - 1, 0)] = top
        return frames / c.fps, peak, np.full(len(frames), target), worst, now

    def _build_plots(self) -> None:
        """The plots are made once and then given new data: uPlot charts removed and added
        again in the same folder come back zero-sized."""
        if all(handle is not None for handle in self.plots.values()):
            self._update_plots()
            return
        for metric in METRICS:
            with self.quality_folder:
                self.plots[metric] = self.server.gui.add_uplot(
                    self._plot_data(metric),
                    (
                        {"label": "t (s)"},
                        {"label": LABELS[metric], "stroke": _COLOURS[metric], "width": 1.5},
                        {"label": "target", "stroke": "#d62728", "dash": (4.0, 4.0), "width": 1.0},
                        {
                            "label": "worst",
                            "stroke": "rgba(214,39,40,0.3)",
                            "fill": "rgba(214,39,40,0.18)",
                        },
                        {"label": "now", "stroke": "#222", "width": 1.0},
                    ),
                    scales={"x": {"time": False}},
                    title=f"{LABELS[metric]}, target {getattr(self.targets.frame, metric):g}",
                    legend={"show": False},
                    height=130,
                )
        self._last_plot = time.monotonic()

    def _update_plots(self) -> None:
        for metric, handle in self.plots.items():
            if handle is not None:
                handle.data = self._plot_data(metric)
        self._last_plot = time.monotonic()

    def _build_worst(self) -> None:
        for b in self.worst_buttons:
            b.remove()
        self.worst_buttons = []
        c = self.clip
        with self.worst_folder:
            for w in c.windows:
                unit = LABELS[w.metric].split("(")[1].rstrip(")")
                b = self.server.gui.add_button(
                    f"{LABELS[w.metric].split(' (')[0]} {w.start / c.fps:.1f}-{w.stop / c.fps:.1f} s: "
                    f"{w.mean:.1f} {unit} ({w.ratio:.1f}x target)"
                )
                b.on_click(lambda _, w=w: (self.pause(), self.seek(w.start)))
                self.worst_buttons.append(b)
            if not c.windows:
                self.worst_buttons.append(self.server.gui.add_markdown("nothing above zero"))

    # -- lifetime ---------------------------------------------------------------------------
    @property
    def url(self) -> str:
        host = socket.gethostname() if self.host in ("0.0.0.0", "::") else self.host
        return f"http://{host}:{self.port}"

    def wait(self) -> None:
        """Serve until stop() (or Ctrl-C in the main thread)."""
        while not self._stop.wait(0.5):
            pass

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        with contextlib.redirect_stdout(sys.stderr):
            self.server.stop()
        for s in self.sources:
            s.close()
