"""``bldgctl serve``: migrate the database, then run the API under uvicorn, in one process.

Kept small on purpose: later issues add options (``--demo``) and lifespan hooks (the
hourly scheduler) through :func:`run_server`'s ``hooks``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import typer
import uvicorn

from service.api.app import LifespanHook, create_app
from service.api.runtime import freeze_after_startup, set_switch_interval, uvicorn_options
from service.cli.common import fail, migrate_or_exit
from service.cli.main import app
from service.core.settings import Settings

log = logging.getLogger("bldgctl.serve")


def run_server(settings: Settings, *, hooks: Sequence[LifespanHook] = ()) -> None:
    """Upgrade a fresh or old database, then serve ``create_app(settings)`` until stopped."""
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    migrate_or_exit(settings)
    set_switch_interval(settings.gil_switch_interval_s)
    application = create_app(settings, lifespan_hooks=[*hooks, freeze_after_startup])
    options = uvicorn_options()
    log.info("serving on http://%s:%d (database %s; loop %s, http %s)", settings.host,
             settings.port, settings.database_url.split("@")[-1], options["loop"],
             options["http"])  # fmt: skip
    try:
        uvicorn.run(application, host=settings.host, port=settings.port,
                    log_level=settings.log_level.lower(), **options)  # fmt: skip
    finally:
        application.state.engine.dispose()


@app.command("serve")
def serve_command(
    host: str | None = typer.Option(None, "--host", help="Listen address (BLDGCTL_HOST)."),
    port: int | None = typer.Option(None, "--port", min=1, max=65535, help="BLDGCTL_PORT."),
    demo: bool = typer.Option(
        False,
        "--demo",
        help="Embedded demo: a simulated house behind a virtual gateway, "
        "on ./bldgctl-demo.db unless BLDGCTL_DATABASE_URL is set.",
    ),
    speed: float = typer.Option(
        2.0, "--speed", min=0.001, help="With --demo: wall-clock seconds per simulated hour."
    ),
    no_scheduler: bool = typer.Option(
        False,
        "--no-scheduler",
        help="API only: leave the hourly cycles to `bldgctl worker` (or another replica).",
    ),
    history_days: float = typer.Option(
        14.0, "--history-days", min=0.25, hidden=True, help="With --demo: days of history."
    ),
) -> None:
    """Run the daemon: create or migrate the database, then serve the API."""
    settings = Settings()
    updates = {k: v for k, v in {"host": host, "port": port}.items() if v is not None}
    settings = settings.model_copy(update=updates)
    if demo:
        from service.demo.run import DemoError, DemoOptions, run_demo

        try:
            run_demo(settings, DemoOptions(speed, history_days), echo=typer.echo)
        except DemoError as exc:
            raise fail(str(exc)) from None
        return
    if no_scheduler or not settings.cycle.scheduler_enabled:
        cycle = settings.cycle.model_copy(update={"scheduler_enabled": False})
        run_server(settings.model_copy(update={"cycle": cycle}))
        return
    from service.cycle.scheduling.leader import SchedulerLockedError, single_scheduler
    from service.cycle.scheduling.scheduler import scheduler_hook

    try:
        # SQLite: one scheduler per database file, held for the life of the process.
        with single_scheduler(settings.database_url):
            run_server(settings, hooks=[scheduler_hook()])
    except SchedulerLockedError as exc:
        raise fail(str(exc)) from None
