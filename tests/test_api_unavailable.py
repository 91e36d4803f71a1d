"""No 5xx for bad input, 503 for the database (issue #18, item 4).

Numbers out of range are 422 problems naming the field; a database that cannot serve
(a table or PostgreSQL schema gone, SQLite locked by another writer past the busy
timeout) is 503 problem+json with
``Retry-After`` and ``/readyz`` 503, and the daemon serves again by itself once the
database is back; any other failure is a 500 problem document, never ``text/plain``.
"""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from typing import Any

import pytest
from fastapi import FastAPI
from sqlalchemy import create_engine
from sqlalchemy.engine import make_url
from starlette.testclient import TestClient

from service.api.app import create_app
from service.core.settings import Settings
from service.repo.keys import create_key
from tests.helpers.api import BUILDING, auth
from tests.helpers.database import BACKENDS, fresh_db_url

B = "/v1/buildings/house-1"
HUGE = "74223362085494112256"
COLS = "ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw"


def _iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat()


def assert_problem(response: Any, status: int, field: str | None = None) -> dict[str, Any]:
    assert response.status_code == status, response.text
    assert response.headers["content-type"] == "application/problem+json", response.headers
    body: dict[str, Any] = response.json()
    assert body["status"] == status and body["detail"]
    if field is not None:
        assert field in {e["field"] for e in body.get("errors", [])}, body
    return body


@pytest.fixture(params=BACKENDS)
def served(
    request: pytest.FixtureRequest, tmp_path: Any
) -> Iterator[tuple[str, str, FastAPI, TestClient, dict[str, str]]]:
    """(back-end, URL, app, client, operator headers) with house-1, on a database that a
    SQLite writer gives up on after 100 ms."""
    url = fresh_db_url(request, tmp_path)
    app = create_app(Settings(database_url=url, sqlite_busy_timeout_ms=100))
    with app.state.sessionmaker() as s:
        token = create_key(s, role="operator")[1]
        s.commit()
    headers = auth(token)
    with TestClient(app) as client:
        assert client.post("/v1/buildings", json=BUILDING, headers=headers).status_code == 201
        yield request.param, url, app, client, headers
    app.state.engine.dispose()


def test_numbers_out_of_range_are_422_naming_the_field(served: Any) -> None:
    _, _, _, client, headers = served
    r = client.get(f"{B}/params/history", params={"before": HUGE}, headers=headers)
    assert_problem(r, 422, "before")
    assert_problem(client.delete(f"{B}/away/{HUGE}", headers=headers), 422, "away_id")
    r = client.get(f"{B}/telemetry", params={"limit": HUGE}, headers=headers)
    assert_problem(r, 422, "limit")
    ts = _iso(int(time.time()) // 300 * 300 - 3600)
    digits = "9" * 400
    row = f'"ts": "{ts}", "t_in_c": {digits}, "t_out_c": 1, "q_sol_wm2": 0, "p_hp_kw": 1'
    raw = '{"samples": [{' + row + ', "p_bh_kw": 0}]}'
    json_headers = {**headers, "content-type": "application/json"}
    r = client.post(f"{B}/telemetry", content=raw, headers=json_headers)
    assert_problem(r, 422, "samples[0].t_in_c")
    csv_headers = {**headers, "content-type": "text/csv"}
    for value in (digits, "1e400"):
        body = f"{COLS}\n{ts},20,1,0,{value},0\n"
        r = client.post(f"{B}/telemetry", content=body, headers=csv_headers)
        assert_problem(r, 422, "samples[0].p_hp_kw")


def _break_and_restore(backend: str, url: str) -> tuple[Any, Any]:
    """(break, restore): make the database unable to serve the daemon, and undo it."""
    if backend == "sqlite":
        path = make_url(url).database
        holder: dict[str, sqlite3.Connection] = {}

        def lock() -> None:  # another process holding the write lock past the timeout
            conn = sqlite3.connect(str(path), isolation_level=None)
            conn.execute("BEGIN IMMEDIATE")
            holder["c"] = conn

        def unlock() -> None:
            holder.pop("c").rollback()

        return lock, unlock
    options = make_url(url).query["options"]
    schema = str(options).split("search_path=")[1]
    admin = create_engine(url)

    def rename(a: str, b: str) -> None:
        with admin.begin() as conn:
            conn.exec_driver_sql(f'ALTER SCHEMA "{a}" RENAME TO "{b}"')

    def restore() -> None:
        rename(schema + "_gone", schema)
        admin.dispose()

    return (lambda: rename(schema, schema + "_gone")), restore


def test_a_table_gone_is_503_and_the_daemon_recovers(served: Any) -> None:
    _, url, _app, client, headers = served
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.exec_driver_sql("ALTER TABLE buildings RENAME TO buildings_gone")
    try:
        r = client.get(B, headers=headers)
        problem = assert_problem(r, 503)
        assert problem["type"].endswith("unavailable")
        assert int(r.headers["retry-after"]) > 0
        ready = client.get("/readyz")
        assert ready.status_code == 503 and "retry-after" in ready.headers
        assert ready.json()["checks"]["database"].startswith("error")
    finally:
        with engine.begin() as conn:
            conn.exec_driver_sql("ALTER TABLE buildings_gone RENAME TO buildings")
        engine.dispose()
    assert client.get(B, headers=headers).status_code == 200
    assert client.get("/readyz").status_code == 200


def test_an_unreachable_database_is_503_and_the_daemon_recovers(served: Any) -> None:
    backend, url, _app, client, headers = served
    assert client.get(B, headers=headers).status_code == 200
    break_it, restore = _break_and_restore(backend, url)
    break_it()
    try:
        for _ in range(3):  # every request, not only the first on a pooled connection
            r = client.post(f"{B}/hold", json={"setpoint_c": 21.0}, headers=headers)
            assert_problem(r, 503)
            assert "retry-after" in r.headers
            r = client.get(B, headers=headers)
            if backend == "sqlite":  # WAL: readers go on while another process writes
                assert r.status_code == 200
            else:
                assert_problem(r, 503)
        assert client.get("/readyz").status_code == (200 if backend == "sqlite" else 503)
    finally:
        restore()
    assert client.get(B, headers=headers).status_code == 200
    assert client.get("/readyz").status_code == 200
    assert client.post(f"{B}/hold", json={"setpoint_c": 21.0}, headers=headers).is_success


def test_any_other_failure_is_a_500_problem(served: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    _, _, _, client, headers = served

    def broken(*_a: Any, **_k: Any) -> Any:
        raise RuntimeError("a bug")

    monkeypatch.setattr("service.api.routers.buildings.buildings_page", broken)
    problem = assert_problem(client.get("/v1/buildings", headers=headers), 500)
    assert "a bug" not in problem["detail"]  # details go to the log only


def test_csv_the_csv_module_cannot_read_is_422(served: Any) -> None:
    _, _, _, client, headers = served
    body = "ts\r,t_in_c\n"  # a carriage return inside an unquoted field (found by Schemathesis)
    r = client.post(f"{B}/telemetry", content=body, headers={**headers, "content-type": "text/csv"})
    assert_problem(r, 422)


def test_503_and_429_are_documented_problems(served: Any) -> None:
    _, _, _, client, _ = served
    spec = client.get("/openapi.json").json()
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            answer = operation["responses"].get("503")
            assert answer is not None, (method, path)
            if path != "/readyz":  # its 503 is its own document
                assert "application/problem+json" in answer["content"], (method, path)
    action = spec["paths"]["/v1/buildings/{building_id}/action"]["get"]["responses"]
    assert "application/problem+json" in action["429"]["content"]
