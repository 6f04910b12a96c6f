"""`stubborn inspect-motion`, `stubborn import-motion`, `stubborn export-motion`."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from ..motionlib.library import LibraryWriter, MotionLibrary
from ..motionlib.stats import clip_summary
from ..motionlib.windows import FIELDS, FIGURES, stored_windows
from .common import (
    JSON_HELP,
    NO_VERIFY,
    console,
    err_console,
    fail,
    human_console,
    print_json,
    print_table,
    signal_name,
    stop_exit,
    user_errors,
    verify_or_fail,
)


@user_errors
def inspect_motion(
    library: Path = typer.Argument(..., help="Motion library (.h5)"),
    clip: str | None = typer.Option(
        None, "--clip", help="Show one clip only, with its worst windows"
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
    plot: Path | None = typer.Option(
        None, "--plot", help="Write joint trajectories and root path of a clip (PNG)"
    ),
    render: Path | None = typer.Option(
        None, "--render", help="Render a clip headless to .mp4 or .gif"
    ),
    seconds: float | None = typer.Option(
        None, "--seconds", help="Render at most this many seconds"
    ),
    start: float = typer.Option(0.0, "--start", help="Render from this time in the clip (s)"),
    no_skeleton: bool = typer.Option(
        False, "--no-skeleton", help="Render without the source stick figure and support boxes"
    ),
    verify: bool = typer.Option(
        False,
        "--verify",
        help="Read every chunk of every dataset and report OK "
        "or what is damaged (exit code 2 if anything is)",
    ),
    no_verify: bool = NO_VERIFY,
) -> None:
    """Summarise a motion library: clips, frames, robot, per-clip statistics and quality metrics."""
    if verify:
        verify_or_fail(library, human_console(as_json))
    lib = MotionLibrary.open(library, verify=not no_verify)
    if not lib.checksummed:
        by = lib.writer or "an older Stubborn"
        err_console.print(
            f"note: {library} was written without checksums (by {by}): damage in it cannot "
            "be detected; the next `retarget --resume` or `import-motion --append` on it "
            "rewrites it with them",
            highlight=False,
        )
    clips = [lib.clip(clip)] if clip else lib.clips
    rows = [clip_summary(lib, c) for c in clips]
    for r, c in zip(rows, clips):  # support above the floor (schema 2): retarget/mapping/support.py
        r["worst_windows"] = {
            figure: [dict(zip(FIELDS, w)) for w in windows]
            for figure, windows in stored_windows(c.quality).items()
        }
        r["support_boxes"] = c.support
        flat = lib.flat_ground[c.start : c.stop]
        r["flat_ground_pct"] = 100 * float(flat.mean())
        edges = np.flatnonzero(np.diff(np.concatenate([[1], flat.astype(np.int8), [1]])))
        r["not_flat_frames"] = edges.reshape(-1, 2).tolist()  # [start, stop) library frames
    summary = {
        "path": str(library),
        "schema_version": lib.schema_version,
        "fps": lib.fps,
        "robot": lib.robot_name,
        "robot_fingerprint": lib.fingerprint,
        "writer": lib.writer,
        "checksums": lib.checksummed,
        "num_clips": len(lib.clips),
        "num_frames": lib.num_frames,
        "duration_s": lib.duration,
        "num_joints": len(lib.joint_names),
        "num_bodies": len(lib.body_names),
        "runs": lib.runs,
        "clips": rows,
    }
    if as_json:
        print_json(summary)
    else:
        _print_library_table(lib, library, rows)
        _print_support(lib, rows)
        if clip:
            _print_windows(library, rows[0])
    target = clips[0].name if clips else None
    out = human_console(as_json)
    if (plot or render) and len(clips) != 1 and not clip:
        out.print(f"(plotting/rendering the first clip, {target!r}; choose one with --clip)")
    if plot:
        from ..motionlib.plots import plot_clip

        out.print(f"plot: {plot_clip(lib, target, plot)}")
    if render:
        from ..motionlib.render import render_qpos

        f = lib.clip_fields(target)
        first = int(round(start * lib.fps))
        if not 0 <= first < lib.clip(target).length:
            raise ValueError(
                f"--start {start} s is outside clip {target!r} "
                f"({lib.clip(target).length / lib.fps:.1f} s)"
            )
        qpos = np.concatenate([f["root_pos"], f["root_quat"], f["joint_pos"]], axis=1)[first:]
        # The scaled source skeleton (stick figure) and the support boxes, where stored
        skeleton = None if no_skeleton else lib.source_keypoints(target)
        boxes = [] if no_skeleton else lib.clip(target).support
        path = render_qpos(
            qpos,
            lib.fps,
            render,
            max_seconds=seconds,
            skeleton=None if skeleton is None else skeleton[first:],
            skeleton_names=lib.source_keypoint_names,
            boxes=boxes,
        )
        out.print(f"render: {path}")


def _print_support(lib: MotionLibrary, rows: list[dict]) -> None:
    for r in rows:
        if r["support_boxes"]:
            tops = ", ".join(f"{b['top']:.2f}" for b in r["support_boxes"])
            console.print(
                f"{r['name']}: stands above the floor on {len(r['support_boxes'])} "
                f"support box(es), tops {tops} m; flat ground "
                f"{r['flat_ground_pct']:.0f}% of frames (episodes start only there)"
            )
            console.print(
                "  not flat: "
                + ", ".join(
                    f"{a / lib.fps:.1f}-{b / lib.fps:.1f} s" for a, b in r["not_flat_frames"]
                )
            )


def _print_windows(library: Path, row: dict) -> None:
    """The clip's stored worst windows (motionlib/windows.py), and how to render one."""
    name, windows = row["name"], row["worst_windows"]
    if not windows:
        console.print(f"{name}: no worst windows stored (retargeted before they were)")
        return
    length = max(w["end_s"] - w["start_s"] for ws in windows.values() for w in ws)
    console.print(f"worst {length:g} s windows of {name} (start-end s: mean):")
    for figure, label in FIGURES.items():
        cells = [
            f"{w['start_s']:.1f}-{w['end_s']:.1f} s: {w['value']:.2f}"
            for w in windows.get(figure, [])
        ]
        console.print(f"  {label:20s} " + ("; ".join(cells) or "none"), highlight=False)
    first = next(iter(windows.values()))[0]
    console.print(
        f"render one: stubborn inspect-motion {library} --clip {name} --render {name}.mp4 "
        f"--start {first['start_s']:.1f} --seconds {length:g}",
        highlight=False,
        soft_wrap=True,
    )


# Quality figures shown per clip (every metric is in --json).
_QUALITY_COLUMNS = {
    "keypoint_err_mean_mm": "kp mm",
    "floor_penetration_max_mm": "pen mm",
    "foot_slide_mean_cm_s": "slide cm/s",
    "self_collision_pct": "self %",
    "joint_limit_violations": "lim viol",
}


def _print_library_table(lib: MotionLibrary, library: Path, rows: list[dict]) -> None:
    console.print(
        f"[bold]{library}[/]: {len(lib.clips)} clips, {lib.num_frames:,} frames, "
        f"{lib.duration / 60:.1f} min at {lib.fps:g} Hz; robot {lib.robot_name} "
        f"({lib.fingerprint}); schema v{lib.schema_version}; written by {lib.writer}"
    )
    quality = [k for k in _QUALITY_COLUMNS if any(k in r["quality"] for r in rows)]
    table = Table()
    table.add_column("clip", no_wrap=True)
    for col in ("frames", "s", "travel m", "max speed rad/s", "min margin rad"):
        table.add_column(col, justify="right")
    for key in quality:
        table.add_column(_QUALITY_COLUMNS[key], justify="right")

    def short(joint: str) -> str:
        return joint.removesuffix("_joint")

    for r in rows:
        q = r["quality"]
        table.add_row(
            r["name"],
            str(r["frames"]),
            f"{r['duration_s']:.1f}",
            f"{r['root_travel_m']:.2f}",
            f"{r['max_joint_speed']:.2f} {short(r['max_joint_speed_joint'])}",
            f"{r['min_limit_margin']:.3f} {short(r['min_limit_margin_joint'])}",
            *(f"{q[k]:.2f}" if k in q else "-" for k in quality),
        )
    print_table(table)


@user_errors
def import_motion(
    paths: list[Path] = typer.Argument(..., help="Unitree CSV, GMR .pkl or motion .npz files"),
    output: Path = typer.Option(..., "-o", "--output", help="Library to write (.h5)"),
    fmt: str | None = typer.Option(
        None, "--format", help="unitree-csv | gmr-pkl | motion-npz (default: by extension)"
    ),
    layout: str | None = typer.Option(
        None,
        "--layout",
        help="Body/joint layout of .npz files without body_names: mjlab | beyondmimic | stubborn "
        "(default: detected from the body count and the kinematics)",
    ),
    fps: float | None = typer.Option(
        None, "--fps", help="Source frame rate override (CSV default 30)"
    ),
    library_fps: float = typer.Option(50.0, "--library-fps", help="Library rate (Hz)"),
    append: bool = typer.Option(False, "--append", help="Add to an existing library"),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing library"),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
) -> None:
    """Import robot trajectories from other tools into a motion library (all or nothing).

    Reads Unitree's LAFAN1 CSV, GMR pickles, and motion npz files in mjlab's or BeyondMimic's
    layout (as `stubborn export-motion` writes them, or as their own csv_to_npz.py does).
    """
    from ..motionlib.interop import read_trajectory

    out = human_console(as_json)
    # Read and validate everything before writing, so a bad file leaves nothing written.
    trajs = [read_trajectory(p, fmt, fps, layout) for p in paths]
    names = [t.name for t in trajs]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        fail(f"duplicate clip names {sorted(dup)}: rename the files")
    writer = LibraryWriter(output, fps=library_fps, append=append, overwrite=overwrite)
    for note in writer.notes():
        err_console.print(note, highlight=False, soft_wrap=True)
    writer.check_space()  # an append copies the library: refuse now if the copy cannot fit
    writer.record_run(
        "import-motion",
        {
            "paths": [str(p) for p in paths],
            "format": fmt,
            "layout": layout,
            "fps": fps,
            "library_fps": library_fps,
        },
    )
    done = []
    try:
        for t in trajs:
            info = writer.add(t)
            done.append(
                {
                    "name": info.name,
                    "frames": info.length,
                    "source_file": t.source_file,
                    "source_format": t.source_format,
                    "source_fps": t.source_fps or t.fps,
                }
            )
            out.print(
                f"{t.source_file} ({t.source_format}): clip {info.name!r}, {info.length} frames",
                highlight=False,
            )
    except KeyboardInterrupt:  # Ctrl-C, SIGTERM: all or nothing, so nothing
        writer.abort()
        err_console.print(f"interrupted ({signal_name()}): {output} left as it was")
        raise typer.Exit(stop_exit()) from None
    except BaseException:
        writer.abort()
        raise
    writer.commit()
    out.print(f"wrote {output}", highlight=False)
    if as_json:
        print_json({"output": str(output), "fps": library_fps, "clips": done})


@user_errors
def export_motion(
    library: Path = typer.Argument(..., help="Motion library (.h5)"),
    clip: str = typer.Option(..., "--clip", help="Clip to export"),
    output: Path = typer.Option(..., "-o", "--output", help="Motion .npz to write"),
    layout: str = typer.Option(
        "mjlab",
        "--format",
        help="Whose trainer reads the file: mjlab (its G1: 30 bodies in MJCF order, Unitree joint "
        "order) | beyondmimic (Isaac Lab's articulation: 30 bodies and 29 joints "
        "breadth-first). Default: mjlab",
    ),
    fps: float | None = typer.Option(
        None, "--fps", help="Output rate (default: the format's, 50 Hz)"
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP),
    no_verify: bool = NO_VERIFY,
) -> None:
    """Export one clip as a motion npz that mjlab's or BeyondMimic's tracking task reads.

    Keys fps, joint_pos, joint_vel, body_pos_w, body_quat_w (wxyz), body_lin_vel_w,
    body_ang_vel_w, with the bodies and joints in that trainer's order and count (plus
    joint_names and body_names, which `stubborn import-motion` reads back).
    """
    from ..motionlib.interop import (
        EXPORT_LAYOUTS,
        motion_layouts,
    )
    from ..motionlib.interop import export_motion as write_npz

    if layout not in EXPORT_LAYOUTS:
        fail(f"--format must be one of {', '.join(EXPORT_LAYOUTS)}, got {layout!r}")
    lib = MotionLibrary.open(library, verify=not no_verify)
    path = write_npz(lib, clip, output, layout, fps)
    lay = motion_layouts()[layout]
    with np.load(path) as d:
        frames = int(d["joint_pos"].shape[0])
        rate = float(d["fps"][0])
    human_console(as_json).print(
        f"wrote {path}: clip {clip!r}, {frames} frames at {rate:g} Hz, {len(lay.body_names)} bodies "
        f"and {len(lay.joint_names)} joints in {layout}'s order",
        highlight=False,
    )
    if as_json:
        print_json(
            {
                "output": str(path),
                "format": layout,
                "clip": clip,
                "frames": frames,
                "fps": rate,
                "body_names": list(lay.body_names),
                "joint_names": list(lay.joint_names),
            }
        )
