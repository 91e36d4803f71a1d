"""``bldgctl db``: database maintenance."""

from __future__ import annotations

from pathlib import Path

import typer
from sqlalchemy.exc import SQLAlchemyError

from service.cli.app import app
from service.cli.common import engine_or_exit, fail
from service.core.settings import Settings
from service.db.migrate import MigrationError, current_revision, upgrade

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


@db_app.command("backup")
def backup_command(
    path: Path = typer.Argument(..., help="The copy to write (must not exist yet)."),
) -> None:
    """Write a consistent copy of the SQLite database while the daemon serves and ingests
    (PostgreSQL: prints the pg_dump command to use instead)."""
    from service.db.backup import BackupError, backup

    settings = Settings()
    try:
        info = backup(settings.database_url, path, busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    except BackupError as exc:
        raise fail(str(exc)) from None
    typer.echo(
        f"backup written to {info.path}: schema revision {info.revision}, "
        f"{info.size_bytes} bytes, {info.telemetry_rows} telemetry rows, integrity ok"
    )


@db_app.command("restore")
def restore_command(
    path: Path = typer.Argument(..., help="A copy written by `bldgctl db backup`."),
) -> None:
    """Replace the SQLite database by a backup (the daemon must be stopped; the database
    it replaces is kept beside it)."""
    from service.db.backup import BackupError, restore

    settings = Settings()
    try:
        info, kept = restore(
            settings.database_url, path, busy_timeout_ms=settings.sqlite_busy_timeout_ms
        )
    except BackupError as exc:
        raise fail(str(exc)) from None
    where = f"; the database it replaced is kept as {kept}" if kept else ""
    typer.echo(
        f"restored {path} to {info.path}: schema revision {info.revision}, "
        f"{info.telemetry_rows} telemetry rows{where}"
    )
