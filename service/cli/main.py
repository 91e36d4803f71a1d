"""Entry point of the ``bldgctl`` console script.

Each command group lives in its own module under ``service.cli`` and is registered here,
so the root app stays a table of contents.
"""

from __future__ import annotations

import sys

from service.cli.app import app


def _register() -> None:
    # Command modules register themselves on `app` (service.cli.app) when imported.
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
