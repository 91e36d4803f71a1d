"""Entry point of the ``bldgctl`` console script.

Each command group lives in its own module under ``service.cli`` and is registered here,
so the root app stays a table of contents.
"""

from __future__ import annotations

import sys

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


def _register() -> None:
    # Command modules register themselves on `app` when imported (one line each).
    # --- command registrations (keep one import per line) ---
    import service.cli.buildings
    import service.cli.cycle
    import service.cli.db
    import service.cli.experiment
    import service.cli.keys
    import service.cli.serve
    import service.cli.simulate
    import service.cli.train
    import service.cli.worker  # noqa: F401


def main() -> None:
    """Console-script entry point."""
    _register()
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
