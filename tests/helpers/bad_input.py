"""Bodies, URLs and checks shared by the bad-input tests (test_bad_input, test_wire_types):
house-1 with two hours of telemetry, a snapshot of every table, problem documents."""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from typing import Any

from fastapi import FastAPI
from sqlalchemy import func, select
from starlette.testclient import TestClient

from controller.units import HOUR_S
from service.db.models import Base, Building
from tests.helpers.api import auth

NOW = int(time.time())


T0 = (NOW // HOUR_S - 30) * HOUR_S


B = "/v1/buildings/house-1"


TEL = f"{B}/telemetry"


FC = f"{B}/forecast"


PRICE = f"{B}/discomfort-price"


COLS = ("ts", "t_in_c", "t_out_c", "q_sol_wm2", "p_hp_kw", "p_bh_kw")


def iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat()


def sample(k: int, **over: Any) -> dict[str, Any]:
    row = {"ts": iso(T0 + 300 * k), "t_in_c": 20.5, "t_out_c": 3.0, "q_sol_wm2": 50.0,
           "p_hp_kw": 1.2, "p_bh_kw": 0.0}  # fmt: skip
    row.update(over)
    return row


def snapshot(app: FastAPI) -> dict[str, Any]:
    """Row count of every table, and the building's settings."""
    with app.state.sessionmaker() as s:
        counts = {
            t.name: s.scalar(select(func.count()).select_from(t))
            for t in Base.metadata.sorted_tables
        }
        b = s.get(Building, "house-1")
        assert b is not None
        counts["house-1"] = (b.w_c, b.calibration_needed, b.updated_ts, b.p_hp_max_kw)
    return counts


def role_keys(make_key: Any, operator_key: str) -> dict[str, dict[str, str]]:
    """Headers of a gateway, a homeowner (both of house-1) and an operator key."""
    return {
        "gateway": auth(make_key("gateway", "house-1")),
        "homeowner": auth(make_key("homeowner", "house-1")),
        "operator": auth(operator_key),
    }


def seed_house(client: TestClient, keys: dict[str, dict[str, str]]) -> dict[str, dict[str, str]]:
    """house-1 with two hours of good telemetry and a forecast, so "unchanged" is not
    trivially an empty database."""
    out = client.post(
        TEL, json={"samples": [sample(k) for k in range(24)]}, headers=keys["gateway"]
    )
    assert out.json()["accepted"] == 24
    hours = [{"ts": iso(T0 + k * HOUR_S), "t_out_c": 2.0, "q_sol_wm2": 0.0} for k in range(6)]
    assert client.post(FC, json={"hours": hours}, headers=keys["gateway"]).status_code == 200
    return keys


def post_raw(client: TestClient, url: str, body: Any, headers: dict[str, str]) -> Any:
    """POST JSON text that may hold NaN and ±Infinity (``json=`` cannot send them)."""
    raw = json.dumps(body, allow_nan=True)
    return client.post(url, content=raw, headers={**headers, "content-type": "application/json"})


def assert_problem(response: Any, status: int, *fields: str) -> dict[str, Any]:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    problem: dict[str, Any] = response.json()
    assert problem["status"] == status and problem["detail"]
    named = {e["field"] for e in problem.get("errors", [])}
    for f in fields:
        assert f in named, (f, problem)
    return problem


def assert_all_rows_rejected(response: Any, expected: list[tuple[str, str]]) -> None:
    """The per-row design: 200, nothing accepted, each row's field and reason listed."""
    assert response.status_code == 200, response.text
    body = response.json()
    assert (body["accepted"], body["duplicates"], body["rejected"]) == (0, 0, len(expected))
    got = [(r["field"], r["reason"]) for r in body["rejections"]]
    assert [g[0] for g in got] == [e[0] for e in expected]
    for (_, reason), (_, want) in zip(got, expected, strict=True):
        assert want in reason, (reason, want)
