"""Database back-ends of the tests (SQLite; PostgreSQL with ``TEST_DATABASE_URL``), one
schema per run, and raw rows: telemetry past the repository's checks, building clones."""

from __future__ import annotations

import os
import secrets
import shutil
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, create_engine, inspect, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

from service.db.models import Base


def raw_insert(session: Session, building_id: str, samples: list[Any], received_ts: int) -> None:
    conn = session.connection()
    mark = "?" if conn.dialect.paramstyle == "qmark" else "%s"
    columns = "building_id, ts, t_in_c, t_out_c, q_sol_wm2, p_hp_kw, p_bh_kw, defrost, received_ts"
    conn.exec_driver_sql(
        f"INSERT INTO telemetry ({columns}) VALUES ({', '.join([mark] * 9)})",
        [(building_id, *x, received_ts) for x in samples],
    )


_TABLES = ("telemetry", "telemetry_hourly", "param_versions", "plans", "cycle_runs")


def clone_building(engine: Engine, source: str, target: str) -> None:
    """Copy a building and every row of it under a new id (portable INSERT … SELECT)."""
    with engine.begin() as conn:
        for table in ("buildings", *_TABLES):
            key = "id" if table == "buildings" else "building_id"
            cols = [
                c["name"]
                for c in inspect(conn).get_columns(table)
                if not (table == "param_versions" and c["name"] == "id")  # autoincrement
            ]
            picked = ", ".join(":t" if c == key else c for c in cols)
            conn.execute(
                text(
                    f"INSERT INTO {table} ({', '.join(cols)}) "
                    f"SELECT {picked} FROM {table} WHERE {key} = :s"
                ),
                {"t": target, "s": source},
            )


POSTGRES_ENV = "TEST_DATABASE_URL"


BACKENDS = ["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)]


def postgres_url_or_skip() -> str:
    url = os.environ.get(POSTGRES_ENV)
    if not url:
        pytest.skip(f"{POSTGRES_ENV} is unset: no PostgreSQL server to test against")
    return url


def _schema_url(base: str, schema: str) -> str:
    return (
        make_url(base)
        .update_query_dict({"options": f"-csearch_path={schema}"})
        .render_as_string(hide_password=False)
    )


def create_pg_schema(base: str) -> tuple[str, str]:
    """(schema name, URL whose search_path is that new, empty schema)."""
    schema = f"bldgctl_test_{os.getpid()}_{secrets.token_hex(4)}"
    admin = create_engine(base)
    with admin.begin() as conn:
        conn.exec_driver_sql(f'CREATE SCHEMA "{schema}"')
    admin.dispose()
    return schema, _schema_url(base, schema)


def drop_pg_schema(base: str, schema: str) -> None:
    admin = create_engine(base)
    with admin.begin() as conn:
        conn.exec_driver_sql(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')
    admin.dispose()


def fresh_db_url(request: pytest.FixtureRequest, tmp: Path, name: str = "bldgctl") -> str:
    """A migrated, empty database of the back-end ``request.param`` ("sqlite": a copy of
    the migrated template in ``tmp``; "postgres": the session's schema, truncated)."""
    if request.param == "sqlite":
        target = tmp / f"{name}.db"
        shutil.copyfile(request.getfixturevalue("sqlite_template"), target)
        return f"sqlite:///{target}"
    url: str = request.getfixturevalue("postgres_migrated_url")
    engine = create_engine(url)
    tables = ", ".join(f'"{t.name}"' for t in Base.metadata.sorted_tables)
    with engine.begin() as conn:
        conn.execute(text(f"TRUNCATE {tables} RESTART IDENTITY CASCADE"))
    engine.dispose()
    return url
