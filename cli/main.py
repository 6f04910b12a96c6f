"""The `stubborn` command line."""

from __future__ import annotations

import typer

from stubborn.cli import motion

app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="Stubborn: retarget human motion to the Unitree G1 and train one policy that tracks it all.",
    pretty_exceptions_enable=False,
)
app.command("inspect-motion")(motion.inspect_motion)
app.command("import-motion")(motion.import_motion)
app.command("export-motion")(motion.export_motion)


def _register_optional() -> None:
    """Commands whose modules pull heavy dependencies register lazily-imported wrappers."""
    from stubborn.cli import commands

    commands.register(app)


_register_optional()

if __name__ == "__main__":
    app()
