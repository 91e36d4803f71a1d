"""Engine construction: one URL setting for SQLite and PostgreSQL."""

from __future__ import annotations

from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.pool import StaticPool


def is_sqlite(url: str) -> bool:
    """Whether ``url`` names a SQLite database."""
    return make_url(url).get_backend_name() == "sqlite"


def _install_sqlite_pragmas(engine: Engine, *, busy_timeout_ms: int) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        cur = dbapi_conn.cursor()
        # WAL: readers (the gateway polling /action) never block the hourly writer, and a
        # crash cannot corrupt the database mid-write.
        cur.execute("PRAGMA journal_mode=WAL")
        # Wait for a lock instead of failing at once when the CLI and the daemon both write.
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        # SQLite ignores REFERENCES unless told; keys and rows must name real buildings.
        cur.execute("PRAGMA foreign_keys=ON")
        # With WAL, NORMAL is durable against application crashes and much faster than FULL
        # on bulk ingest; a power cut may lose only the last transactions.
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()


def make_engine(url: str, *, busy_timeout_ms: int = 5000, echo: bool = False) -> Engine:
    """An engine for ``url`` with the daemon's connection set-up.

    SQLite connections get the pragmas above (one connect hook) and may be used from the
    worker threads FastAPI runs synchronous endpoints in; an in-memory SQLite database uses
    one shared connection so that every session sees the same data.
    """
    kwargs: dict[str, Any] = {"echo": echo}
    if is_sqlite(url):
        kwargs["connect_args"] = {"check_same_thread": False}
        database = make_url(url).database
        if database in (None, "", ":memory:"):
            kwargs["poolclass"] = StaticPool
        engine = create_engine(url, **kwargs)
        _install_sqlite_pragmas(engine, busy_timeout_ms=busy_timeout_ms)
        return engine
    kwargs["pool_pre_ping"] = True
    return create_engine(url, **kwargs)
