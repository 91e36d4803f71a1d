"""The root ``bldgctl`` Typer app: the command modules of ``service.cli`` register on it,
and :mod:`service.cli.main` imports them all."""

from __future__ import annotations

import typer

from controller import __version__

app = typer.Typer(
    name="bldgctl",
    help="Building-controller daemon: learning, physics-informed differentiable MPC.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"bldgctl {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """bldgctl: plans heat-pump and backup-heater power for homes, every hour."""
