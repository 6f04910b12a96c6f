"""Registration of the retarget / train / eval / export / play commands."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    pass
