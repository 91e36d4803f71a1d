"""The SQLite connect hook sets every pragma on every connection; URLs select back-ends."""

from __future__ import annotations

from pathlib import Path

import pytest
from sqlalchemy import text

from service.db.engine import is_sqlite, make_engine


def test_sqlite_pragmas_on_each_connection(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'p.db'}", busy_timeout_ms=1234)
    try:
        for _ in range(2):  # a second pooled/new connection gets them too
            with engine.connect() as conn:
                assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
                assert conn.execute(text("PRAGMA busy_timeout")).scalar() == 1234
                assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
                assert conn.execute(text("PRAGMA synchronous")).scalar() == 2  # FULL
            engine.dispose()
    finally:
        engine.dispose()


def test_synchronous_follows_the_setting(tmp_path: Path) -> None:
    """FULL by default (docs/reliability.md, "Durability"); NORMAL when asked for; the
    app's engine takes BLDGCTL_SQLITE_SYNCHRONOUS."""
    from service.api.app import create_app
    from service.core.settings import Settings

    assert Settings().sqlite_synchronous == "FULL"
    url = f"sqlite:///{tmp_path / 's.db'}"
    for name, code in (("FULL", 2), ("NORMAL", 1)):
        app = create_app(Settings(database_url=url, sqlite_synchronous=name))
        try:
            with app.state.engine.connect() as conn:
                assert conn.execute(text("PRAGMA synchronous")).scalar() == code
        finally:
            app.state.engine.dispose()
    with pytest.raises(ValueError, match="synchronous"):
        make_engine(url, synchronous="OFF")


def test_a_new_database_vacuums_incrementally(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite:///{tmp_path / 'v.db'}")
    try:
        with engine.begin() as conn:
            conn.execute(text("CREATE TABLE t (x INTEGER)"))
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA auto_vacuum")).scalar() == 2  # INCREMENTAL
    finally:
        engine.dispose()


def test_in_memory_sqlite_shares_one_connection() -> None:
    engine = make_engine("sqlite://")
    try:
        with engine.begin() as conn:
            conn.execute(text("CREATE TABLE t (x INTEGER)"))
            conn.execute(text("INSERT INTO t VALUES (1)"))
        with engine.connect() as conn:
            assert conn.execute(text("SELECT x FROM t")).scalar() == 1
    finally:
        engine.dispose()


def test_backend_detection() -> None:
    assert is_sqlite("sqlite:///./bldgctl.db")
    assert not is_sqlite("postgresql+psycopg://postgres@127.0.0.1:5432/test")
