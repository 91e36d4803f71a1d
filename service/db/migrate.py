"""Run the Alembic migrations of the installed ``migrations`` package programmatically."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine
from sqlalchemy.engine import Connection

from service.db.engine import make_engine


class MigrationError(RuntimeError):
    """The database could not be brought to the requested revision."""


def alembic_config() -> Config:
    """An Alembic config whose script_location is the installed ``migrations`` package."""
    import migrations

    # __path__ rather than importlib.resources: an editable install may expose the
    # package as a namespace, whose resource path cannot be turned into a string.
    location = Path(next(iter(migrations.__path__)))
    cfg = Config()
    cfg.set_main_option("script_location", str(location))
    return cfg


@contextmanager
def sqlite_foreign_keys_off(conn: Connection) -> Iterator[None]:
    """Disable SQLite foreign keys while batch migrations copy and drop tables.

    With foreign keys on, dropping the old copy of ``buildings`` would cascade-delete every
    row that references it. The pragma only works outside a transaction, so it is issued
    before the migration's transaction begins.
    """
    if conn.dialect.name != "sqlite":
        yield
        return
    conn.exec_driver_sql("PRAGMA foreign_keys=OFF")
    try:
        yield
    finally:
        conn.exec_driver_sql("PRAGMA foreign_keys=ON")


def _run(engine: Engine, action: str, revision: str) -> None:
    cfg = alembic_config()
    with engine.connect() as conn, sqlite_foreign_keys_off(conn):
        cfg.attributes["connection"] = conn
        try:
            if action == "upgrade":
                command.upgrade(cfg, revision)
            else:
                command.downgrade(cfg, revision)
        except Exception as exc:  # alembic raises a variety of types
            raise MigrationError(f"{action} to {revision!r} failed: {exc}") from exc
        conn.commit()


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the database of ``engine`` up to ``revision`` (default: the newest)."""
    _run(engine, "upgrade", revision)


def downgrade(engine: Engine, revision: str) -> None:
    """Take the database of ``engine`` down to ``revision`` (``base`` empties it)."""
    _run(engine, "downgrade", revision)


def upgrade_url(url: str, revision: str = "head") -> None:
    """:func:`upgrade` on a fresh engine for ``url``, disposed afterwards."""
    engine = make_engine(url)
    try:
        upgrade(engine, revision)
    finally:
        engine.dispose()


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at, None when it was never migrated."""
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def head_revision() -> str:
    """The newest revision of the migrations package."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:
        raise MigrationError("the migrations package has no revisions")
    return head
