"""Helpers shared by the CLI commands: one-line errors and a migrated database."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import typer
from sqlalchemy import Engine
from sqlalchemy.exc import ArgumentError, SQLAlchemyError

from service.core.settings import Settings
from service.db.engine import make_engine
from service.db.migrate import MigrationError, upgrade


def fail(message: str, code: int = 1) -> typer.Exit:
    """Print a one-line error on stderr and return the Exit to raise."""
    first = message.strip().splitlines()[0] if message.strip() else "failed"
    typer.echo(f"error: {first}", err=True)
    return typer.Exit(code)


def engine_or_exit(settings: Settings) -> Engine:
    """An engine for the configured URL, or a one-line error for a bad URL."""
    try:
        return make_engine(
            settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms,
            synchronous=settings.sqlite_synchronous,
        )  # fmt: skip
    except (ArgumentError, ValueError, ImportError) as exc:
        raise fail(f"bad database URL: {exc}") from None


def migrate_or_exit(settings: Settings) -> None:
    """Bring the database to the newest revision, or exit with a one-line error."""
    with migrated_engine(settings):
        return


@contextmanager
def migrated_engine(settings: Settings | None = None) -> Iterator[Engine]:
    """An engine on a database brought to the newest revision; one-line errors on failure."""
    engine = engine_or_exit(settings or Settings())
    try:
        try:
            upgrade(engine)
        except (MigrationError, SQLAlchemyError) as exc:
            raise fail(str(exc)) from None
        yield engine
    finally:
        engine.dispose()
