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


def is_tty() -> bool:
    return sys.stderr.isatty()
