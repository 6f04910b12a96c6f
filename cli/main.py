"""The `stubborn` command line."""

from __future__ import annotations

import typer

from .eval import evaluate, export, play
from .motion import export_motion, import_motion, inspect_motion
from .retarget import retarget
from .sim2sim import sim2sim
from .train import train
from .view import view

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="Stubborn: retarget human motion to the Unitree G1 and train one policy that tracks it all.",
    pretty_exceptions_enable=False,
    rich_markup_mode="markdown",
)
app.command("retarget")(retarget)
app.command("inspect-motion")(inspect_motion)
app.command("import-motion")(import_motion)
app.command("export-motion")(export_motion)
app.command("train")(train)
app.command("eval")(evaluate)
app.command("export")(export)
app.command("play")(play)
app.command("sim2sim")(sim2sim)
app.command("view")(view)

if __name__ == "__main__":
    app()
