"""Dialect-aware INSERT … ON CONFLICT helpers shared by the repositories."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import ARRAY, ColumnElement, Executable, String, Table, any_, literal
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.engine import CursorResult
from sqlalchemy.engine.cursor import CursorFetchStrategy
from sqlalchemy.orm import InstrumentedAttribute, Session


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


#: Most ids bound into one ``IN (...)``: within SQLite's variable limit (32 766 since
#: 3.32) and psycopg's 65 535 parameters, with room for a statement's other parameters.
IN_MAX = 5000


def id_slices(ids: Sequence[str]) -> list[Sequence[str]]:
    """``ids`` in slices of at most :data:`IN_MAX` (one statement each; a chunk of the
    fleet cycle is normally a single slice)."""
    return [ids[i : i + IN_MAX] for i in range(0, len(ids), IN_MAX)]


def plain_rows(session: Session, stmt: Executable) -> list[tuple[Any, ...]]:
    """Every row of a Core ``select`` as the driver's own tuples.

    Bulk reads of the fleet cycle fetch hundreds of thousands of rows per chunk; building
    SQLAlchemy ``Row`` objects (and running result processors) for each costs about as
    much as the database's own work. Only for columns whose driver value is already the
    wanted one: numbers and strings (SQLite returns booleans as 0/1). Statement events
    (``before_cursor_execute``) fire as for any statement.
    """
    result = session.execute(stmt)
    try:
        if isinstance(result, CursorResult) and type(result.cursor_strategy) is CursorFetchStrategy:
            return list(result.cursor.fetchall())
        return [tuple(r) for r in result]  # a buffered strategy: through SQLAlchemy
    finally:
        result.close()


def id_in(
    session: Session, column: ColumnElement[str] | InstrumentedAttribute[str], ids: Sequence[str]
) -> ColumnElement[bool]:
    """``column IN ids``; on PostgreSQL ``column = ANY(:ids)`` with one array parameter,
    so a chunk's statement has the same text for any number of ids (no thousand
    placeholders to render and parse, and psycopg can prepare it)."""
    if session.get_bind().dialect.name == "postgresql":
        return column == any_(literal(list(ids), ARRAY(String())))
    return column.in_(list(ids))
