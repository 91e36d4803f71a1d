"""Engine construction: one URL setting for SQLite and PostgreSQL."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.pool import StaticPool


def is_sqlite(url: str) -> bool:
    """Whether ``url`` names a SQLite database."""
    return make_url(url).get_backend_name() == "sqlite"


SYNCHRONOUS = ("FULL", "NORMAL")


def _install_sqlite_pragmas(engine: Engine, *, busy_timeout_ms: int, synchronous: str) -> None:
    if synchronous not in SYNCHRONOUS:
        raise ValueError(f"synchronous: must be one of {SYNCHRONOUS}, got {synchronous!r}")

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        cur = dbapi_conn.cursor()
        # Incremental auto-vacuum, so that the daily purge can give freed pages back to the
        # file system (service.retention). It takes effect only in a database that has no
        # table yet; an older file keeps its mode until one VACUUM converts it
        # (service.retention.ensure_incremental_vacuum, run by `serve` and `db purge`).
        cur.execute("PRAGMA auto_vacuum=INCREMENTAL")
        # WAL: readers (the gateway polling /action) never block the hourly writer, and a
        # crash cannot corrupt the database mid-write.
        cur.execute("PRAGMA journal_mode=WAL")
        # Wait for a lock instead of failing at once when the CLI and the daemon both write.
        cur.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
        # SQLite ignores REFERENCES unless told; keys and rows must name real buildings.
        cur.execute("PRAGMA foreign_keys=ON")
        # FULL (the default, BLDGCTL_SQLITE_SYNCHRONOUS): every commit syncs the WAL, so an
        # acknowledged write survives an OS crash and a power loss. NORMAL syncs only at
        # checkpoints: durable against a crash of this process, but an OS crash or power
        # loss may roll back the newest commits (never corrupting the file).
        cur.execute(f"PRAGMA synchronous={synchronous}")
        cur.close()


def make_engine(
    url: str, *, busy_timeout_ms: int = 5000, echo: bool = False, synchronous: str = "FULL"
) -> Engine:
    """An engine for ``url`` with the daemon's connection set-up.

    SQLite connections get the pragmas above (one connect hook) and may be used from the
    worker threads FastAPI runs synchronous endpoints in; an in-memory SQLite database uses
    one shared connection so that every session sees the same data. ``synchronous`` is
    SQLite's pragma (``FULL`` or ``NORMAL``; see docs/reliability.md for what each keeps).
    """
    kwargs: dict[str, Any] = {"echo": echo}
    if is_sqlite(url):
        kwargs["connect_args"] = {"check_same_thread": False}
        database = make_url(url).database
        if database in (None, "", ":memory:"):
            kwargs["poolclass"] = StaticPool
        engine = create_engine(url, **kwargs)
        _install_sqlite_pragmas(engine, busy_timeout_ms=busy_timeout_ms, synchronous=synchronous)
        return engine
    kwargs["pool_pre_ping"] = True
    return create_engine(url, **kwargs)


def sqlite_path(url: str) -> Path | None:
    """The file of a SQLite URL (None for other databases and in-memory SQLite)."""
    u = make_url(url)
    if u.get_backend_name() != "sqlite" or u.database in (None, "", ":memory:"):
        return None
    return Path(u.database)
