"""`stubborn retarget`: human motion files (LAFAN1 BVH, AMASS npz) -> G1 motion library."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import typer
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from ..motionlib.windows import is_window_key
from .common import (
    JSON_HELP,
    err_console,
    fail,
    human_console,
    is_tty,
    print_json,
    print_table,
    signal_name,
    stop_exit,
    user_errors,
)

# Figures shown per clip, label and format (the full report goes to the library and to --report).
_COLUMNS = {
    "keypoint_err_mean_mm": ("kp mm", "{:.2f}"),
    "floor_penetration_max_mm": ("pen mm", "{:.2f}"),
    "foot_slide_mean_cm_s": ("slide cm/s", "{:.2f}"),
    "foot_float_max_mm": ("float mm", "{:.2f}"),
    "self_collision_pct": ("self %", "{:.2f}"),
    "joint_limit_violations": ("lim viol", "{:.2f}"),
    "joint_speed_ratio_max": ("speed/lim", "{:.2f}"),
    "jerk_mean": ("jerk", "{:.2f}"),
    # source glitches repaired before the IK (retarget/io/cleaning.py)
    "source_repaired_frames": ("fixed fr", "{:.0f}"),
    "source_repaired_joints": ("fixed j", "{:.0f}"),
}


@user_errors
def retarget(
    paths: list[Path] | None = typer.Argument(
        None,
        help="BVH/npz files or folders (searched recursively); default: the bundled sample walk",
    ),
    output: Path = typer.Option(..., "-o", "--output", help="Motion library to write (.h5)"),
    jobs: int = typer.Option(0, "--jobs", "-j", help="Worker processes (default: all cores)"),
    fps: float = typer.Option(50.0, "--fps", help="Library frame rate (Hz)"),
    resume: bool = typer.Option(
        False, "--resume", help="Keep the clips already in the output and skip them"
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output library"),
    report: Path | None = typer.Option(
        None, "--report", help="Write the per-clip report (JSON) to this file"
    ),
    as_json: bool = typer.Option(False, "--json", help=JSON_HELP + ": the per-clip report"),
    solver: str = typer.Option("mink", "--solver", help="IK backend: mink | placo"),
    fmt: str | None = typer.Option(None, "--format", help="Force the input format: bvh | amass"),
    body_map: str | None = typer.Option(
        None, "--body-map", help="Body map toml (default: by format)"
    ),
    body_model: Path | None = typer.Option(
        None, "--body-model", help="SMPL+H/SMPL-X model for AMASS shapes (needs the smplx extra)"
    ),
    self_collision: bool = typer.Option(
        True, "--self-collision/--no-self-collision", help="Self-collision avoidance in the IK"
    ),
    start: float = typer.Option(
        0.0,
        "--start",
        help="Retarget from this second of each source file on (the clip name says the range, "
        "e.g. walk_10-30s)",
    ),
    end: float | None = typer.Option(
        None, "--end", help="Retarget up to this second of each source file (default: its end)"
    ),
) -> None:
    """Retarget human motion to the Unitree G1 and write a motion library.

    Every clip is solved by IK (mink, or placo), cleaned (contacts planted, filtered, limits held,
    nothing below the floor) and checked; its quality report is stored with it. A clip that fails
    is reported with its file, reason and frame and the others go on; the exit code is 1 if any
    failed. Ctrl-C (or SIGTERM, SIGHUP) keeps the clips finished so far.
    """
    from dataclasses import replace

    from ..motionlib.files import atomic_write_text
    from ..motionlib.library import LibraryWriter
    from ..motionlib.robot import data_path
    from ..retarget.batch import ClipJob
    from ..retarget.ik import IKParams
    from ..retarget.io import SOURCE_FORMATS as FORMATS
    from ..retarget.io import SourceRange, clip_name, find_motion_files
    from ..retarget.pipeline import SOLVERS, RetargetConfig

    console = human_console(as_json)

    if solver not in SOLVERS:
        fail(f"--solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    if fmt is not None and fmt not in FORMATS:
        fail(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if not fps > 0:
        fail(f"--fps must be positive, got {fps}")
    if resume and overwrite:
        fail("--resume and --overwrite exclude each other")
    if jobs < 0:
        fail(f"--jobs must be >= 0, got {jobs}")
    try:
        source_range = SourceRange(start, end)
    except ValueError as exc:
        fail(str(exc))
    if body_model is not None:
        import importlib.util

        if not body_model.exists():
            fail(f"--body-model {body_model}: no such file or folder")
        if importlib.util.find_spec("smplx") is None:
            fail("--body-model needs the optional 'smplx' package: pip install 'stubborn[smpl]'")
    if not paths:
        paths = [data_path("sample_walk.bvh")]
    files = find_motion_files(list(paths), fmt)
    if not files:
        fail("no motion files (.bvh, .npz) found in " + ", ".join(map(str, paths)))
    config = RetargetConfig(
        solver=solver, body_map=body_map, ik=replace(IKParams(), collision=self_collision)
    )
    workers = jobs or os.cpu_count() or 1

    results = []
    t_start = time.perf_counter()
    try:
        # A KeyboardInterrupt leaving this block commits the clips written so far.
        with LibraryWriter(
            output, fps=fps, append=resume and output.exists(), overwrite=overwrite
        ) as writer:
            for note in writer.notes():
                console.print(note, highlight=False, soft_wrap=True)
            all_jobs = [
                ClipJob(
                    f, clip_name(f, root) + source_range.suffix(), fmt, body_model, source_range
                )
                for f, root in files
            ]
            todo = [j for j in all_jobs if not writer.has_clip(j.name)]
            if len(todo) < len(all_jobs):
                console.print(
                    f"resume: {len(all_jobs) - len(todo)} clip(s) already in {output}, skipped"
                )
            names = [j.name for j in todo]
            dupes = sorted({n for n in names if names.count(n) > 1})
            if dupes:
                fail(f"several files give the same clip name: {', '.join(dupes)}")
            if todo:
                writer.check_space()  # an append copies the library: refuse now if it cannot
            writer.record_run(
                "retarget",
                {
                    **dataclasses.asdict(config),
                    "fps": fps,
                    "workers": workers,
                    "sources": [str(p) for p in paths],
                    "format": fmt,
                    "body_model": str(body_model) if body_model else None,
                    "start_s": start,
                    "end_s": end,
                },
            )
            frames_done = _run(todo, config, fps, workers, writer, results, t_start, console)
    except KeyboardInterrupt:
        done = sum(r.status == "ok" for r in results)
        err_console.print(
            f"interrupted ({signal_name()}): {done} clip(s) written to {output}, the library is "
            "valid; rerun with --resume to finish",
            highlight=False,
        )
        raise typer.Exit(stop_exit()) from None
    elapsed = time.perf_counter() - t_start
    _print_summary(results, frames_done, elapsed, workers, output, console)
    doc = _report(results, output, elapsed, workers)
    if report:
        atomic_write_text(report, json.dumps(doc, indent=2))
        console.print(f"report: {report}", highlight=False)
    if as_json:
        print_json(doc)
    if any(r.status == "failed" for r in results):
        raise typer.Exit(1)


def _run(
    todo, config, fps: float, workers: int, writer, results: list, t_start: float, console
) -> int:
    """Retarget `todo`, append each good clip to `writer`, report the others; returns source frames."""
    from ..retarget.batch import retarget_jobs

    frames_done = 0
    progress = Progress(
        TextColumn("[bold]retarget"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("clips"),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=err_console,
        disable=not is_tty(),
    )
    with progress, contextlib.closing(retarget_jobs(todo, config, fps, workers)) as jobs:
        task = progress.add_task("retarget", total=len(todo), rate="")
        for res in jobs:  # closing(): the pool stops whatever ends the loop (a signal, a full disk)
            results.append(res)
            frames_done += res.source_frames
            if res.status == "ok":
                writer.add_frames(res.traj, res.frames)
            elif res.status == "failed":
                err_console.print(
                    f"[red]failed[/] {res.job.name}: {res.error}", highlight=False, soft_wrap=True
                )
            else:
                console.print(
                    f"skipped {res.job.path}: {res.error}", highlight=False, soft_wrap=True
                )
            rate = frames_done / max(time.perf_counter() - t_start, 1e-9)
            progress.update(task, advance=1, rate=f"{rate:,.0f} frames/s")
    return frames_done


def _print_summary(
    results, frames: int, elapsed: float, workers: int, output: Path, console
) -> None:
    ok = [r for r in results if r.status == "ok"]
    if ok:
        table = Table(title="quality per clip", title_justify="left")
        table.add_column("clip", no_wrap=True)
        table.add_column("frames", justify="right")
        for label, _ in _COLUMNS.values():
            table.add_column(label, justify="right")
        for r in ok:
            q = r.traj.quality
            cells = (fmt.format(q[k]) if k in q else "-" for k, (_, fmt) in _COLUMNS.items())
            table.add_row(r.job.name, str(r.source_frames), *cells)
        print_table(table, console)
    failed = sum(r.status == "failed" for r in results)
    skipped = sum(r.status == "skipped" for r in results)
    console.print(
        f"{len(ok)} clip(s) written to {output}, {failed} failed, {skipped} skipped; "
        f"{frames:,} source frames in {elapsed:.1f} s ({frames / max(elapsed, 1e-9):,.0f} frames/s, "
        f"{workers} worker(s))"
    )


def _report(results, output: Path, elapsed: float, workers: int) -> dict:
    clips = []
    for r in results:
        row = {
            "name": r.job.name,
            "file": str(r.job.path),
            "status": r.status,
            "source_frames": r.source_frames,
        }
        if r.status == "ok":
            row["source_range_s"] = r.traj.source_range_s
            row["quality"] = r.traj.quality
            row["support_boxes"] = r.traj.support_boxes  # source frames
            row["times_s"] = r.times
        else:
            row["error"] = r.error
            row["frame"] = r.frame
        clips.append(row)
    ok = [r.traj.quality for r in results if r.status == "ok"]
    summary = {}
    # figures every clip has; a worst window's seconds are per clip, not to be averaged
    keys = [k for k in (ok[0] if ok else ()) if all(k in q for q in ok) and not is_window_key(k)]
    for key in keys:
        values = np.array([q[key] for q in ok])
        summary[key] = {"mean": float(values.mean()), "max": float(values.max())}
    return {
        "output": str(output),
        "elapsed_s": elapsed,
        "workers": workers,
        "summary": summary,
        "clips": clips,
    }
