"""Shared CLI plumbing: clear errors with exit code 2, rich console."""

from __future__ import annotations

import functools
import sys

import typer
from rich.console import Console

console = Console()
err_console = Console(stderr=True)

EXIT_BAD_INPUT = 2


def user_errors(fn):
    """Turn the project's input errors (ValueError subclasses, missing files) into a one-line
    message on stderr and exit code 2, instead of a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (ValueError, FileNotFoundError, KeyError) as exc:
            err_console.print(f"[bold red]error:[/] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(EXIT_BAD_INPUT) from None

    return wrapper


def fail(message: str, code: int = EXIT_BAD_INPUT):
    err_console.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def require_library(library) -> None:
    """Refuse now, before any set-up or output, a path that is no readable motion library (reads
    its header and clip table only); the LibraryError becomes one message and exit code 2 under
    :func:`user_errors`. None (the command's default library) is checked where it is resolved."""
    if library is not None:
        from stubborn.motionlib.library import MotionLibrary

        MotionLibrary.open(library, fields=())


def verify_or_fail(library) -> None:
    """`--verify`: read every chunk of a motion library; print OK or what is damaged (exit 2)."""
    from stubborn.motionlib.library import verify_library

    report = verify_library(library)
    for line in report.lines():
        (console if report.ok else err_console).print(line, highlight=False, soft_wrap=True)
    if not report.ok:
        raise typer.Exit(EXIT_BAD_INPUT)


def is_tty() -> bool:
    return sys.stderr.isatty()
