"""`stubborn inspect-motion`, `stubborn import-motion`, `stubborn export-motion`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.table import Table

from stubborn.cli.common import console, fail, user_errors
from stubborn.motionlib.library import LibraryWriter, MotionLibrary
from stubborn.motionlib.stats import clip_summary


@user_errors
def inspect_motion(
    library: Path = typer.Argument(..., help="Motion library (.h5)"),
    clip: Optional[str] = typer.Option(None, "--clip", help="Show one clip only"),
    as_json: bool = typer.Option(False, "--json", help="Print machine-readable JSON"),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write joint trajectories and root path of a clip (PNG)"),
    render: Optional[Path] = typer.Option(None, "--render", help="Render a clip headless to .mp4 or .gif"),
    seconds: Optional[float] = typer.Option(None, "--seconds", help="Render at most this many seconds"),
    start: float = typer.Option(0.0, "--start", help="Render from this time in the clip (s)"),
    no_skeleton: bool = typer.Option(False, "--no-skeleton", help="Render without the source stick "
                                     "figure and support boxes"),
) -> None:
    """Summarise a motion library: clips, frames, robot, per-clip statistics and quality metrics."""
    lib = MotionLibrary.open(library)
    clips = [lib.clip(clip)] if clip else lib.clips
    rows = [clip_summary(lib, c) for c in clips]
    for r, c in zip(rows, clips):  # support above the floor (schema 2): retarget/mapping/support.py
        r["support_boxes"] = c.support
        flat = lib.flat_ground[c.start:c.stop]
        r["flat_ground_pct"] = 100 * float(flat.mean())
        edges = np.flatnonzero(np.diff(np.concatenate([[1], flat.astype(np.int8), [1]])))
        r["not_flat_frames"] = edges.reshape(-1, 2).tolist()  # [start, stop) library frames
    summary = {
        "path": str(library), "schema_version": lib.schema_version, "fps": lib.fps,
        "robot": lib.robot_name, "robot_fingerprint": lib.fingerprint, "writer": lib.writer,
        "num_clips": len(lib.clips), "num_frames": lib.num_frames, "duration_s": lib.duration,
        "num_joints": len(lib.joint_names), "num_bodies": len(lib.body_names), "runs": lib.runs, "clips": rows,
    }
    if as_json:
        print(json.dumps(summary, indent=2))
    else:
        console.print(f"[bold]{library}[/]: {len(lib.clips)} clips, {lib.num_frames:,} frames, "
                      f"{lib.duration / 60:.1f} min at {lib.fps:g} Hz; robot {lib.robot_name} "
                      f"({lib.fingerprint}); schema v{lib.schema_version}; written by {lib.writer}")
        table = Table(show_lines=False)
        for col in ("clip", "frames", "s", "root travel m", "max joint speed rad/s", "min limit margin rad", "quality"):
            table.add_column(col, overflow="fold")
        for r in rows:
            q = ", ".join(f"{k}={v:.3g}" for k, v in r["quality"].items())
            table.add_row(r["name"], str(r["frames"]), f"{r['duration_s']:.1f}", f"{r['root_travel_m']:.2f}",
                          f"{r['max_joint_speed']:.2f} ({r['max_joint_speed_joint']})",
                          f"{r['min_limit_margin']:.3f} ({r['min_limit_margin_joint']})", q)
        console.print(table)
        for r in rows:
            if r["support_boxes"]:
                tops = ", ".join(f"{b['top']:.2f}" for b in r["support_boxes"])
                console.print(f"{r['name']}: stands above the floor on {len(r['support_boxes'])} "
                              f"support box(es), tops {tops} m; flat ground "
                              f"{r['flat_ground_pct']:.0f}% of frames (episodes start only there)")
                console.print("  not flat: " + ", ".join(f"{a / lib.fps:.1f}-{b / lib.fps:.1f} s"
                                                          for a, b in r["not_flat_frames"]))
    target = clips[0].name if clips else None
    if (plot or render) and len(clips) != 1 and not clip:
        console.print(f"(plotting/rendering the first clip, {target!r}; choose one with --clip)")
    if plot:
        from stubborn.motionlib.plots import plot_clip

        console.print(f"plot: {plot_clip(lib, target, plot)}")
    if render:
        from stubborn.motionlib.render import render_qpos

        f = lib.clip_fields(target)
        first = int(round(start * lib.fps))
        if not 0 <= first < lib.clip(target).length:
            raise ValueError(f"--start {start} s is outside clip {target!r} "
                             f"({lib.clip(target).length / lib.fps:.1f} s)")
        qpos = np.concatenate([f["root_pos"], f["root_quat"], f["joint_pos"]], axis=1)[first:]
        # The scaled source skeleton (stick figure) and the support boxes, where stored
        skeleton = None if no_skeleton else lib.source_keypoints(target)
        boxes = [] if no_skeleton else lib.clip(target).support
        out = render_qpos(qpos, lib.fps, render, max_seconds=seconds,
                          skeleton=None if skeleton is None else skeleton[first:],
                          skeleton_names=lib.source_keypoint_names, boxes=boxes)
        console.print(f"render: {out}")


@user_errors
def import_motion(
    paths: list[Path] = typer.Argument(..., help="Unitree CSV, GMR .pkl or BeyondMimic .npz files"),
    output: Path = typer.Option(..., "-o", "--output", help="Library to write (.h5)"),
    fmt: Optional[str] = typer.Option(None, "--format", help="unitree-csv | gmr-pkl | beyondmimic-npz (default: by extension)"),
    fps: Optional[float] = typer.Option(None, "--fps", help="Source frame rate override (CSV default 30)"),
    library_fps: float = typer.Option(50.0, "--library-fps", help="Library rate (Hz)"),
    append: bool = typer.Option(False, "--append", help="Add to an existing library"),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing library"),
) -> None:
    """Import robot trajectories from other tools into a motion library (all or nothing)."""
    from stubborn.motionlib.interop import read_trajectory

    # Read and validate everything before writing, so a bad file leaves nothing written.
    trajs = [read_trajectory(p, fmt, fps) for p in paths]
    names = [t.name for t in trajs]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        fail(f"duplicate clip names {sorted(dup)}: rename the files")
    writer = LibraryWriter(output, fps=library_fps, append=append, overwrite=overwrite)
    writer.record_run("import-motion", {"paths": [str(p) for p in paths], "format": fmt, "fps": fps,
                                        "library_fps": library_fps})
    try:
        for t in trajs:
            info = writer.add(t)
            console.print(f"{t.source_file}: clip {info.name!r}, {info.length} frames")
    except BaseException:
        writer.abort()
        raise
    writer.commit()
    console.print(f"wrote {output}")


@user_errors
def export_motion(
    library: Path = typer.Argument(..., help="Motion library (.h5)"),
    clip: str = typer.Option(..., "--clip", help="Clip to export"),
    output: Path = typer.Option(..., "-o", "--output", help="BeyondMimic motion .npz"),
    fps: float = typer.Option(50.0, "--fps", help="Output rate (BeyondMimic uses 50 Hz)"),
) -> None:
    """Export one clip to a BeyondMimic motion npz (their trainer can read it)."""
    from stubborn.motionlib.interop import export_beyondmimic

    lib = MotionLibrary.open(library)
    console.print(f"wrote {export_beyondmimic(lib, clip, output, fps)}")
