"""Registration of the retarget / train / eval / export / play commands."""

from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    from stubborn.cli.train import train; app.command("train")(train)  # noqa: E702
    from stubborn.cli.retarget import retarget; app.command("retarget")(retarget)  # noqa: E702
    from stubborn.cli.eval import evaluate, export, play
    app.command("eval")(evaluate)
    app.command("export")(export)
    app.command("play")(play)
