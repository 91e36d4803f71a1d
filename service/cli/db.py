"""``bldgctl db``: database maintenance."""

from __future__ import annotations

import typer
from sqlalchemy.exc import SQLAlchemyError

from service.cli.common import engine_or_exit, fail
from service.cli.main import app
from service.db.migrate import MigrationError, current_revision, upgrade
from service.settings import Settings

db_app = typer.Typer(help="Database maintenance.", no_args_is_help=True)
app.add_typer(db_app, name="db")


@db_app.command("upgrade")
def upgrade_command(
    revision: str = typer.Argument("head", help="Target revision (default: the newest)."),
) -> None:
    """Create or migrate the database named by BLDGCTL_DATABASE_URL."""
    engine = engine_or_exit(Settings())
    try:
        upgrade(engine, revision)
        typer.echo(f"database at revision {current_revision(engine)}")
    except (MigrationError, SQLAlchemyError) as exc:
        raise fail(str(exc)) from None
    finally:
        engine.dispose()


@db_app.command("purge")
def purge_command(
    dry_run: bool = typer.Option(
        False, "--dry-run", help="Print what would be deleted; delete nothing."
    ),
    vacuum: bool = typer.Option(
        False,
        "--vacuum",
        help="SQLite: first switch an older file to incremental auto-vacuum (one VACUUM, "
        "which holds the write lock while it rewrites the file: stop the daemon first).",
    ),
) -> None:
    """Delete what the BLDGCTL_RETENTION_* settings no longer keep, and print it."""
    from service.db.session import now_ts
    from service.retention import ensure_incremental_vacuum, purge

    settings = Settings()
    engine = engine_or_exit(settings)
    try:
        if vacuum and not dry_run and ensure_incremental_vacuum(engine):
            typer.echo("database switched to incremental auto-vacuum")
        report = purge(engine, settings, now_ts=now_ts(), dry_run=dry_run)
    except SQLAlchemyError as exc:
        raise fail(str(exc)) from None
    finally:
        engine.dispose()
    for line in report.lines():
        typer.echo(line)
    if report.skipped:
        raise typer.Exit(1)
