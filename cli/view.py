"""`stubborn view`: the browser viewer of motion libraries (stubborn.motionlib.viewer)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

import typer

from .common import err_console, user_errors


@user_errors
def view(
    libraries: list[Path] = typer.Argument(..., help="Motion libraries (.h5), one or more"),
    clip: str | None = typer.Option(None, "--clip", help="Clip shown first (default: the worst)"),
    host: str = typer.Option(
        "127.0.0.1", "--host", help="Address to listen on (0.0.0.0: every interface)"
    ),
    port: int = typer.Option(8080, "--port", help="Port to listen on"),
    evals: list[Path] = typer.Option(
        [],
        "--eval",
        help="`stubborn eval --json` report(s): adds each clip's tracking figures to the list",
    ),
) -> None:
    """Look at motion libraries in a browser: the clips with their stored quality (sortable,
    clips over the targets of data/viewer.toml flagged), the selected clip in 3D (the G1, the
    source skeleton, the support boxes), a timeline in the clip's real time, and per-frame
    keypoint error, foot slide and penetration with the clip's worst seconds one click away.

    Starts a local web server and prints its URL; Ctrl-C stops it. No internet is needed (the web
    client ships inside the viser package). On a remote machine, tunnel the port over SSH:
    `ssh -L 8080:localhost:8080 USER@HOST`, then open http://localhost:8080 on your own machine.
    """
    from ..motionlib.viewer import LibrarySource, ViewerApp, load_eval

    started = time.monotonic()
    reports = [load_eval(p) for p in evals]
    sources = []
    try:
        for path in libraries:
            sources.append(LibrarySource(path))
        app = ViewerApp(sources, reports, host=host, port=port, clip=clip)
    except BaseException:
        for s in sources:
            s.close()
        raise
    clips = sum(len(s.lib.clips) for s in sources)
    frames = sum(s.lib.num_frames for s in sources)
    err_console.print(
        f"{len(sources)} librar{'y' if len(sources) == 1 else 'ies'}, {clips} clips, {frames:,} "
        f"frames, opened in {time.monotonic() - started:.1f} s",
        highlight=False,
    )
    err_console.print(f"stubborn view: open {app.url}   (Ctrl-C to stop)", highlight=False)
    if host in ("127.0.0.1", "localhost"):
        err_console.print(
            f"  from another machine: ssh -L {app.port}:localhost:{app.port} USER@THIS_HOST, "
            f"then open http://localhost:{app.port}",
            highlight=False,
        )
    previous = signal.signal(signal.SIGTERM, _interrupt)  # `kill` stops it as Ctrl-C does
    try:
        app.wait()
    except KeyboardInterrupt:
        err_console.print("stopped", highlight=False)
    finally:
        signal.signal(signal.SIGTERM, previous)
        app.stop()


def _interrupt(signum, frame):
    raise KeyboardInterrupt
