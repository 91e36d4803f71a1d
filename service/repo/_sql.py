"""Dialect-aware INSERT … ON CONFLICT helpers shared by the repositories."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Table
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.orm import Session


class UnsupportedDialectError(ValueError):
    """The database URL names a dialect other than SQLite or PostgreSQL."""


def dialect_insert(session: Session, table: Table) -> Any:
    """An INSERT for ``table`` that supports ``on_conflict_do_*`` on SQLite and PostgreSQL."""
    name = session.get_bind().dialect.name
    if name == "sqlite":
        return sqlite.insert(table)
    if name == "postgresql":
        return postgresql.insert(table)
    raise UnsupportedDialectError(
        f"database dialect {name!r} is not supported: use SQLite or PostgreSQL"
    )


def upsert_rows(
    session: Session,
    table: Table,
    rows: list[dict[str, Any]],
    *,
    keys: tuple[str, ...],
    where_newer: str | None = None,
) -> None:
    """Insert ``rows``, replacing non-key columns of existing rows with the same ``keys``.

    With ``where_newer``, an existing row is only replaced when the incoming value of that
    column is not older than the stored one (newest-issue-wins semantics).
    """
    if not rows:
        return
    stmt = dialect_insert(session, table)
    update = {c: stmt.excluded[c] for c in rows[0] if c not in keys}
    where = None
    if where_newer is not None:
        where = stmt.excluded[where_newer] >= table.c[where_newer]
    stmt = stmt.on_conflict_do_update(index_elements=list(keys), set_=update, where=where)
    session.execute(stmt, rows)
