"""`stubborn view`: a browser viewer (viser) of motion libraries: clip list with the stored quality,
the robot, source skeleton and support boxes in 3D, a timeline, per-frame quality and worst windows.

Modules, in the order data flows: `targets` (data/viewer.toml), `metrics` (per-frame figures from
stored datasets), `source` (clip tables read once, one clip's frames on demand), `scene` (viser
nodes), `server` (the GUI and playback).
"""

from .metrics import FrameMetricParams, FrameMetrics, Window, frame_metrics, worst_windows
from .server import PortInUse, ViewerApp, ViewerConfig, check_port, free_port
from .source import ClipEntry, ClipFrames, LibrarySource, clip_entries, load_eval
from .targets import Column, FrameTargets, Targets, load_targets

__all__ = [
    "ClipEntry",
    "ClipFrames",
    "Column",
    "FrameMetricParams",
    "FrameMetrics",
    "FrameTargets",
    "LibrarySource",
    "PortInUse",
    "Targets",
    "ViewerApp",
    "ViewerConfig",
    "Window",
    "check_port",
    "clip_entries",
    "free_port",
    "frame_metrics",
    "load_eval",
    "load_targets",
    "worst_windows",
]
