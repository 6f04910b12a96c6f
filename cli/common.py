"""Shared CLI plumbing: clear errors with exit code 2, rich console, machine-readable output.

Output convention of every command:
- human-readable output goes to stdout, progress bars and errors to stderr;
- `--json` prints one JSON document to stdout and nothing else (the human-readable output moves
  to stderr), for `stubborn CMD ... --json | jq`;
- where a file is wanted, a path option writes it (`--report PATH`, `-o PATH`);
- tables fit the terminal; when stdout is not a terminal (a pipe, a log file), they are printed
  as plain aligned columns with no box and no wrapping, one line per row;
- messages are never wrapped by Stubborn (soft wrap): a log keeps one line per message.

Stopping: SIGTERM and SIGHUP (a scheduler ending a job, `timeout`, `docker stop`, a closed
terminal) stop every command as Ctrl-C does, with a :class:`Stopped` (a KeyboardInterrupt):
retarget commits the clips done, train saves a checkpoint, eval stops without a report. A second
signal ends the process at once, its worker processes with it. The exit code is 128 + the
signal's number (130 for Ctrl-C, 143 for SIGTERM).
"""

from __future__ import annotations

import contextlib
import functools
import json
import multiprocessing
import os
import signal
import sys
import threading

import typer
from rich.console import Console
from rich.table import Table
from rich.text import Text

console = Console(soft_wrap=True)
err_console = Console(stderr=True, soft_wrap=True)

EXIT_BAD_INPUT = 2


def user_errors(fn):
    """Turn the project's input errors (ValueError subclasses, missing files) and the machine's
    (a full disk, a read-only folder: OSError, :class:`~..motionlib.files.WriteError` naming the
    file and the space needed) into a one-line message on stderr and exit code 2, instead of a
    traceback; SIGTERM and SIGHUP stop the command as Ctrl-C does (:func:`stop_signals`)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            with stop_signals():
                return fn(*args, **kwargs)
        except (ValueError, KeyError, OSError) as exc:
            err_console.print(
                f"[bold red]error:[/] {_message(exc)}", highlight=False, soft_wrap=True
            )
            raise typer.Exit(EXIT_BAD_INPUT) from None
        except KeyboardInterrupt:  # commands that save or commit on a stop catch it first
            err_console.print(f"stopped ({signal_name()})", highlight=False)
            raise typer.Exit(stop_exit()) from None

    return wrapper


def _message(exc: BaseException) -> str:
    from ..motionlib.files import WriteError

    if isinstance(exc, OSError) and not isinstance(exc, WriteError) and exc.strerror:
        return f"{exc.filename}: {exc.strerror}" if exc.filename else exc.strerror
    return str(exc)


class Stopped(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised where the program was, as Ctrl-C raises KeyboardInterrupt."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_stop_state = {"signum": None}  # the first stop signal of the running command


@contextlib.contextmanager
def stop_signals():
    """SIGTERM and SIGHUP raise :class:`Stopped` (Ctrl-C its KeyboardInterrupt, as always); a
    second stop signal kills the worker processes and ends the process at once, by that signal.
    Only in the main thread (signal handlers live there); the previous handlers come back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _stop_state["signum"] = None

    def handler(signum, frame):
        if _stop_state["signum"] is not None:  # the second one: no more cleaning up
            for child in multiprocessing.active_children():
                child.kill()
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        _stop_state["signum"] = signum
        raise KeyboardInterrupt if signum == signal.SIGINT else Stopped(signum)

    previous = {s: signal.signal(s, handler) for s in _STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def stopped_by() -> int | None:
    """The stop signal the running command got (None: none), e.g. after training returned."""
    return _stop_state["signum"]


def stop_exit() -> int:
    """The exit code of a command a stop signal ended: 128 + the signal (130 for Ctrl-C)."""
    return 128 + int(stopped_by() or signal.SIGINT)


def signal_name() -> str:
    """Who stopped the command, for its last message: "Ctrl-C" or the signal's name."""
    signum = stopped_by() or signal.SIGINT
    return "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name


def fail(message: str, code: int = EXIT_BAD_INPUT):
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def require_library(library) -> None:
    """Refuse now, before any set-up or output, a path that is no readable motion library (reads
    its header and clip table only); the LibraryError becomes one message and exit code 2 under
    :func:`user_errors`. None (the command's default library) is checked where it is resolved."""
    if library is not None:
        from ..motionlib.library import MotionLibrary

        MotionLibrary.open(library, fields=())


def verify_or_fail(library, out: Console | None = None) -> None:
    """`--verify`: read every chunk of a motion library; print OK or what is damaged (exit 2)."""
    from ..motionlib.library import verify_library

    report = verify_library(library)
    for line in report.lines():
        ((out or console) if report.ok else err_console).print(line, highlight=False)
    if not report.ok:
        raise typer.Exit(EXIT_BAD_INPUT)


def is_tty() -> bool:
    return sys.stderr.isatty()


# -- machine-readable and log-friendly output ---------------------------------------------------

JSON_HELP = "Print the result as JSON on stdout (other output goes to stderr)"


def human_console(as_json: bool) -> Console:
    """Where human-readable output goes: stdout, or stderr while stdout carries JSON."""
    return err_console if as_json else console


def print_json(doc) -> None:
    """One JSON document on stdout, untouched by rich (no markup, no wrapping)."""
    sys.stdout.write(json.dumps(doc, indent=2) + "\n")
    sys.stdout.flush()


def print_table(table: Table, out: Console | None = None) -> None:
    """A rich table fitted to the terminal, or, when the output is not a terminal, the same
    table as plain aligned columns at their natural width (readable in a log, easy to grep)."""
    out = out or console
    if out.is_terminal:
        out.print(table)
        return
    # Title and caption on their own lines: rich would wrap them to the table's width.
    title, table.title = table.title, None
    caption, table.caption = table.caption, None
    table.box = None
    table.show_edge = False
    table.pad_edge = False
    table.padding = (0, 2, 0, 0)
    table.expand = False
    for column in table.columns:
        column.no_wrap = True
    wide = Console(width=100_000, no_color=True, highlight=False, emoji=False)
    with wide.capture() as cap:
        wide.print(table)
    lines = [line.rstrip() for line in cap.get().splitlines()]
    if title:
        lines.insert(0, _plain(title))
    if caption:
        lines.append(_plain(caption))
    out.file.write("\n".join(lines) + "\n")
    out.file.flush()


def _plain(text) -> str:
    """A title or caption (markup string or rich Text) without its styles."""
    return text.plain if isinstance(text, Text) else Text.from_markup(str(text)).plain


BACKEND_HELP = (
    "Physics: cpu (MuJoCo), warp (MuJoCo Warp, needs the gpu extra) or auto (warp on a CUDA "
    "device, cpu otherwise)"
)


def check_backend(backend: str | None) -> None:
    """Refuse a --backend value the trainer does not know (None: not given)."""
    from ..trainer.physics import BACKENDS

    if backend is not None and backend not in BACKENDS:
        names = f"{', '.join(BACKENDS[:-1])} or {BACKENDS[-1]}"
        raise ValueError(f"--backend must be {names}, got {backend!r}")


TERRAIN = typer.Option(
    None,
    "--terrain/--flat-floor",
    help="Put each clip's support boxes in the physics, or not (default: as the policy was "
    "trained); compares a flat-floor policy on the terrain its motion was recorded on",
)
NO_VERIFY = typer.Option(
    False,
    "--no-verify",
    help="Skip the library's value checks on open (joint limits, unit quaternions, velocities; "
    "faster); checksums are always verified",
)
