"""GET/PUT …/discomfort-price: bounds, audit (who, when, old, new), recalibration flag."""

from __future__ import annotations

import math
from typing import Any

import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from service.repo.audit import list_audit
from service.repo.buildings import mark_calibrated
from tests.helpers.api import BUILDING, auth

URL = "/v1/buildings/house-1/discomfort-price"


@pytest.fixture
def home(make_key: Any, building: dict[str, Any]) -> tuple[dict[str, str], str]:
    token = make_key("homeowner", "house-1")
    return auth(token), token.split("_")[1]


def test_get_and_put_audits_and_flags(
    client: TestClient, app: FastAPI, home: tuple[dict[str, str], str]
) -> None:
    headers, key_id = home
    with app.state.sessionmaker() as s:
        mark_calibrated(s, building_id="house-1")
        s.commit()
    assert client.get(URL, headers=headers).json() == {
        "w_c_usd_per_degc_h": 0.2, "calibration_mode": "online", "calibration_needed": False,
    }  # fmt: skip
    put = client.put(URL, json={"w_c_usd_per_degc_h": 0.5}, headers=headers)
    assert put.status_code == 200
    assert put.json()["w_c_usd_per_degc_h"] == 0.5 and put.json()["calibration_needed"] is True
    # The same value again is no change: no second audit entry.
    client.put(URL, json={"w_c_usd_per_degc_h": 0.5}, headers=headers)
    with app.state.sessionmaker() as s:
        audit = list_audit(s, building_id="house-1")
    assert [(a.actor, a.setting, a.old_value, a.new_value) for a in audit] == [
        (key_id, "w_c", 0.2, 0.5)
    ]
    assert audit[0].at_ts > 1_600_000_000
    assert client.get(URL, headers=headers).json()["w_c_usd_per_degc_h"] == 0.5


@pytest.mark.parametrize(
    "body",
    [
        {"w_c_usd_per_degc_h": 0},
        {"w_c_usd_per_degc_h": -1},
        {"w_c_usd_per_degc_h": 100.01},
        {"w_c_usd_per_degc_h": "lots"},
        {"w_c_usd_per_degc_h": 0.3, "extra": 1},
        {},
    ],
)
def test_out_of_bounds_is_422_and_unchanged(
    client: TestClient, home: tuple[dict[str, str], str], body: dict[str, Any]
) -> None:
    headers, _ = home
    response = client.put(URL, json=body, headers=headers)
    assert response.status_code == 422
    assert response.headers["content-type"].startswith("application/problem+json")
    assert response.json()["errors"]
    assert client.get(URL, headers=headers).json()["w_c_usd_per_degc_h"] == 0.2


def test_non_finite_is_refused(client: TestClient, home: tuple[dict[str, str], str]) -> None:
    headers, _ = home
    raw = '{"w_c_usd_per_degc_h": NaN}'
    response = client.put(URL, content=raw, headers={**headers, "content-type": "application/json"})
    assert response.status_code == 422
    assert math.isclose(client.get(URL, headers=headers).json()["w_c_usd_per_degc_h"], 0.2)


def test_upper_bound_is_inclusive_in_initial_mode(client: TestClient, operator_key: str) -> None:
    body = {**BUILDING, "calibration_mode": "initial"}
    client.post("/v1/buildings", json=body, headers=auth(operator_key))
    response = client.put(URL, json={"w_c_usd_per_degc_h": 100}, headers=auth(operator_key))
    assert response.status_code == 200
    assert response.json() == {
        "w_c_usd_per_degc_h": 100.0, "calibration_mode": "initial", "calibration_needed": True,
    }  # fmt: skip
