"""Shared fixtures: databases (SQLite always; PostgreSQL when TEST_DATABASE_URL is set),
the API app, its client, API keys and a building.

Every database fixture is parametrised over the back-ends, so any test that uses one runs
on PostgreSQL too when ``TEST_DATABASE_URL`` names a server. PostgreSQL runs use a schema
of their own (dropped at the end), so concurrent runs never collide.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import torch
from fastapi import FastAPI
from sqlalchemy import Engine
from sqlalchemy.orm import Session

from service.core.settings import Settings
from service.db.engine import make_engine
from service.db.migrate import upgrade
from service.db.session import make_sessionmaker
from tests.helpers.api import BUILDING, TestClient, auth
from tests.helpers.database import (
    BACKENDS,
    create_pg_schema,
    drop_pg_schema,
    fresh_db_url,
    postgres_url_or_skip,
)

# The suite's problems are tiny: intra-op threads only add spin-wait overhead, which on a
# busy machine slows an MPC solve down many times. Benchmarks set their own threads.
torch.set_num_threads(1)

# Tests drive one key far faster than any client (hundreds of requests a second): the
# per-key rate limit is off unless a test sets it (tests/test_rate_limit.py does).
os.environ.setdefault("BLDGCTL_RATE_LIMIT_RPS", "0")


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


# --- fixtures built by tests.helpers (imported when first used: no torch otherwise) ---


@pytest.fixture(scope="module")
def fitted_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A database with one building after its first fit (:func:`~tests.helpers.cycle.
    fitted_database`); tests work on copies."""
    from tests.helpers.cycle import fitted_database

    return fitted_database(tmp_path_factory.mktemp("fitted"))


@pytest.fixture
def run_scenario(db_url: str) -> Iterator[Any]:
    """A fault scenario through the cycle (:func:`~tests.helpers.faults.scenario_runner`)."""
    from tests.helpers.faults import scenario_runner

    with scenario_runner(db_url) as run:
        yield run


@pytest.fixture
def seeded_keys(
    client: TestClient, building: dict[str, Any], make_key: Callable[..., str], operator_key: str
) -> dict[str, dict[str, str]]:
    """house-1 with telemetry and a forecast; the headers of its keys by role
    (:func:`~tests.helpers.bad_input.seed_house`)."""
    from tests.helpers.bad_input import role_keys, seed_house

    return seed_house(client, role_keys(make_key, operator_key))
