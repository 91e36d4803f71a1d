"""Shared fixtures: databases (SQLite always; PostgreSQL when TEST_DATABASE_URL is set),
the API app, its client, API keys and a building.

Every database fixture is parametrised over the back-ends, so any test that uses one runs
on PostgreSQL too when ``TEST_DATABASE_URL`` names a server. PostgreSQL runs use a schema
of their own (dropped at the end), so concurrent runs never collide.
"""

from __future__ import annotations

import os
import secrets
import shutil
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from fastapi import FastAPI
from service.core.settings import Settings
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session

from service.db.engine import make_engine
from service.db.migrate import upgrade
from service.db.models import Base
from service.db.session import make_sessionmaker

with warnings.catch_warnings():
    # Starlette 1.x prefers httpx2 for its test client; httpx (a dev dependency) still works.
    from starlette.exceptions import StarletteDeprecationWarning

    warnings.simplefilter("ignore", StarletteDeprecationWarning)
    from starlette.testclient import TestClient

# The suite's problems are tiny: intra-op threads only add spin-wait overhead, which on a
# busy 2-core machine made one MPC solve ~50x slower. Benchmarks set their own threads.
torch.set_num_threads(1)

# Tests drive one key far faster than any client (hundreds of requests a second): the
# per-key rate limit is off unless a test sets it (tests/test_rate_limit.py does).
os.environ.setdefault("BLDGCTL_RATE_LIMIT_RPS", "0")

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


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A SQLite file migrated to head once per run; tests get copies."""
    path = tmp_path_factory.mktemp("template") / "template.db"
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    engine.dispose()
    return path


@pytest.fixture(scope="session")
def postgres_migrated_url() -> Iterator[str]:
    """A PostgreSQL schema migrated to head once per run."""
    base = postgres_url_or_skip()
    schema, url = create_pg_schema(base)
    engine = make_engine(url)
    upgrade(engine)
    engine.dispose()
    yield url
    drop_pg_schema(base, schema)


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


@pytest.fixture(params=BACKENDS)
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """The URL of a migrated, empty database of each back-end."""
    return fresh_db_url(request, tmp_path)


@pytest.fixture(params=BACKENDS)
def empty_db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """The URL of a database that was never migrated, of each back-end."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'empty.db'}"
        return
    base = postgres_url_or_skip()
    schema, url = create_pg_schema(base)
    yield url
    drop_pg_schema(base, schema)


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    eng = make_engine(db_url)
    yield eng
    eng.dispose()


@pytest.fixture
def session(engine: Engine) -> Iterator[Session]:
    with make_sessionmaker(engine)() as s:
        yield s


@pytest.fixture
def settings(db_url: str) -> Settings:
    return Settings(database_url=db_url)


@pytest.fixture
def app(settings: Settings) -> Iterator[FastAPI]:
    from service.api.app import create_app

    application = create_app(settings)
    yield application
    application.state.engine.dispose()


@pytest.fixture
def client(app: FastAPI) -> Iterator[TestClient]:
    with TestClient(app) as c:
        yield c


@pytest.fixture
def make_key(app: FastAPI) -> Callable[..., str]:
    """make_key(role, building_id=None) → a new API key stored in the app's database."""
    from service.repo.keys import create_key

    def _make(role: str, building_id: str | None = None) -> str:
        with app.state.sessionmaker() as s:
            _, token = create_key(s, role=role, building_id=building_id)
            s.commit()
        return token

    return _make


def auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


BUILDING: dict[str, Any] = {
    "id": "house-1",
    "name": "Test house",
    "timezone": "Europe/Berlin",
    "p_hp_max_kw": 3.0,
    "p_bh_max_kw": 6.0,
}


@pytest.fixture
def operator_key(make_key: Callable[..., str]) -> str:
    return make_key("operator")


@pytest.fixture
def building(client: TestClient, operator_key: str) -> dict[str, Any]:
    """A building created through the API (``house-1``), as the API returned it."""
    response = client.post("/v1/buildings", json=BUILDING, headers=auth(operator_key))
    assert response.status_code == 201, response.text
    body: dict[str, Any] = response.json()
    return body
