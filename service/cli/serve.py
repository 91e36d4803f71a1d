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
from service.cli.app import app
from service.cli.common import fail, migrated_engine
from service.core.settings import Settings
from service.db.backup import daemon_lock

log = logging.getLogger("bldgctl.serve")


def run_server(settings: Settings, *, hooks: Sequence[LifespanHook] = ()) -> None:
    """Upgrade a fresh or old database, then serve ``create_app(settings)`` until stopped."""
    logging.basicConfig(
        level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    with daemon_lock(settings.database_url):  # `bldgctl db restore` waits for no daemon
        _prepare_database(settings)
        _serve(settings, hooks)


def _prepare_database(settings: Settings) -> None:
    """Back a SQLite file up before a migration, migrate, and switch an older SQLite
    file to incremental auto-vacuum (service.retention) before anything else writes."""
    from service.db.backup import BackupError, backup_before_migration
    from service.db.migrate import head_revision
    from service.retention import ensure_incremental_vacuum

    try:
        copy = backup_before_migration(
            settings.database_url, head_revision(),
            busy_timeout_ms=settings.sqlite_busy_timeout_ms,
        )  # fmt: skip
    except BackupError as exc:
        raise fail(f"no migration without a backup first: {exc}") from None
    if copy is not None:
        log.info("backed the database up to %s before migrating it", copy)
    with migrated_engine(settings) as engine:
        ensure_incremental_vacuum(engine)


def _serve(settings: Settings, hooks: Sequence[LifespanHook]) -> None:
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
    from service.api.scheduler_hook import scheduler_hook
    from service.cycle.scheduling.leader import SchedulerLockedError, single_scheduler

    try:
        # SQLite: one scheduler per database file, held for the life of the process.
        with single_scheduler(settings.database_url):
            run_server(settings, hooks=[scheduler_hook()])
    except SchedulerLockedError as exc:
        raise fail(str(exc)) from None
