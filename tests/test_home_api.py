"""Home settings over the API: holds, away periods, prices, equipment settings, and the
fail-safe schedule of /action (validation errors name the field; changes are audited)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.units import HOUR_S
from service.api.app import create_app
from service.core.clock import ManualClock
from service.core.settings import Settings
from service.core.timeutil import iso
from service.repo.audit import list_audit
from tests.helpers.api import BUILDING, auth

DAY = 1_705_276_800  # 2024-01-15 00:00 UTC
NOW = DAY + 10 * HOUR_S + 600  # 2024-01-15 10:10 UTC = 11:10 in Berlin
BASE = "/v1/buildings/house-1"


@pytest.fixture
def clock() -> ManualClock:
    return ManualClock(NOW)


@pytest.fixture
def app(settings: Settings, clock: ManualClock) -> Iterator[FastAPI]:
    application = create_app(settings, clock=clock)
    yield application
    application.state.engine.dispose()


@pytest.fixture
def keys(client: TestClient, make_key: Callable[..., str]) -> dict[str, str]:
    op = make_key("operator")
    body = {**BUILDING, "bh_lockout_above_c": 5.0, "power_cap_kw": 7.0}
    assert client.post("/v1/buildings", json=body, headers=auth(op)).status_code == 201
    return {
        "operator": op,
        "homeowner": make_key("homeowner", "house-1"),
        "gateway": make_key("gateway", "house-1"),
    }


def fields(response: Any) -> list[str]:
    assert response.headers["content-type"].startswith("application/problem+json")
    return [e["field"] for e in response.json().get("errors", [])]


def test_hold_until_the_next_schedule_change_then_delete(
    client: TestClient, keys: dict[str, str], app: FastAPI
) -> None:
    home = auth(keys["homeowner"])
    r = client.post(f"{BASE}/hold", json={"setpoint_c": 23.5}, headers=home)
    assert r.status_code == 201, r.text
    # Default schedule: 21 °C until 22:00 Berlin = 21:00 UTC.
    assert r.json()["end"] == iso(DAY + 21 * HOUR_S) and r.json()["active"]
    action = client.get(f"{BASE}/action", headers=home).json()
    assert action["source"] == "hold" and action["setpoint_c"] == 23.5
    assert action["fallback_schedule"][0]["setpoint_c"] == 23.5
    assert client.get(f"{BASE}/hold", headers=home).json()["setpoint_c"] == 23.5
    assert client.delete(f"{BASE}/hold", headers=home).status_code == 204
    assert client.get(f"{BASE}/hold", headers=home).status_code == 404
    assert client.delete(f"{BASE}/hold", headers=home).status_code == 404
    with app.state.sessionmaker() as s:
        entries = list_audit(s, building_id="house-1", setting="hold")
    assert [e.new_value is None for e in entries] == [False, True]


@pytest.mark.parametrize(
    ("body", "field", "words"),
    [
        ({"setpoint_c": 21, "end": iso(NOW + 8 * 24 * HOUR_S)}, "end", "7 days"),
        ({"setpoint_c": 21, "end": iso(NOW - HOUR_S)}, "end", "after now"),
        ({"setpoint_c": 69.8}, "setpoint_c", "°F"),
        ({"setpoint_c": 2.0}, "setpoint_c", "[5, 35]"),
    ],
)
def test_hold_validation_names_the_field(
    client: TestClient, keys: dict[str, str], body: dict[str, Any], field: str, words: str
) -> None:
    r = client.post(f"{BASE}/hold", json=body, headers=auth(keys["homeowner"]))
    assert r.status_code == 422 and fields(r) == [field]
    assert words in r.json()["errors"][0]["rule"]


def test_gateway_may_not_set_a_hold(client: TestClient, keys: dict[str, str]) -> None:
    r = client.post(f"{BASE}/hold", json={"setpoint_c": 22}, headers=auth(keys["gateway"]))
    assert r.status_code == 403


def test_away_periods_apply_to_the_fallback_schedule(
    client: TestClient, keys: dict[str, str]
) -> None:
    home = auth(keys["homeowner"])
    start, end = DAY + 12 * HOUR_S, DAY + 16 * HOUR_S  # 13:00–17:00 Berlin
    body = {"start": iso(start), "end": iso(end), "setpoint_c": 15.0}
    r = client.post(f"{BASE}/away", json=body, headers=home)
    assert r.status_code == 201, r.text
    again = client.post(f"{BASE}/away", json=body, headers=home)
    assert again.status_code == 422 and fields(again) == ["start"]
    bad = client.post(f"{BASE}/away", json={**body, "end": iso(start - HOUR_S)}, headers=home)
    assert bad.status_code == 422 and fields(bad) == ["end"]
    schedule = client.get(f"{BASE}/action", headers=home).json()["fallback_schedule"]
    assert len(schedule) == 24
    by_ts = {s["ts"]: s["setpoint_c"] for s in schedule}
    # 15 °C is below the default 16 °C comfort floor: the fallback holds the floor.
    assert by_ts[iso(start)] == 16.0 and by_ts[iso(end - HOUR_S)] == 16.0
    assert by_ts[iso(end)] == 21.0  # back to the comfort schedule
    assert [a["id"] for a in client.get(f"{BASE}/away", headers=home).json()] == [r.json()["id"]]
    assert client.delete(f"{BASE}/away/{r.json()['id']}", headers=home).status_code == 204
    assert client.get(f"{BASE}/away", headers=home).json() == []


def test_backup_lockout_in_the_fallback_schedule(client: TestClient, keys: dict[str, str]) -> None:
    hour = NOW // HOUR_S * HOUR_S
    hours = [{"ts": iso(hour + k * HOUR_S), "t_out_c": 10.0 if k < 6 else 0.0, "q_sol_wm2": 0.0}
             for k in range(24)]  # fmt: skip
    op = auth(keys["operator"])
    assert client.post(f"{BASE}/forecast", json={"hours": hours}, headers=op).status_code < 300
    schedule = client.get(f"{BASE}/action", headers=op).json()["fallback_schedule"]
    assert [s["backup_allowed"] for s in schedule] == [False] * 6 + [True] * 18


def test_prices_round_trip_and_validation(client: TestClient, keys: dict[str, str]) -> None:
    hour = NOW // HOUR_S * HOUR_S
    body = {
        "hours": [{"ts": iso(hour + k * HOUR_S), "usd_per_kwh": 0.1 + 0.01 * k} for k in range(3)]
    }
    r = client.post(f"{BASE}/prices", json=body, headers=auth(keys["homeowner"]))
    assert r.status_code == 200 and r.json()["stored"] == 3, r.text
    got = client.get(f"{BASE}/prices", headers=auth(keys["gateway"])).json()["hours"]
    assert [h["posted"] for h in got[:4]] == [True, True, True, False]
    assert got[1]["usd_per_kwh"] == pytest.approx(0.11) and got[3]["usd_per_kwh"] == 0.15
    bad = {
        "hours": [{"ts": iso(hour + 60), "usd_per_kwh": 0.1}, {"ts": iso(hour), "usd_per_kwh": 50}]
    }
    r = client.post(f"{BASE}/prices", json=bad, headers=auth(keys["operator"]))
    assert r.status_code == 422 and set(fields(r)) == {"hours[0].ts", "hours[1].usd_per_kwh"}


def test_building_settings_validated_audited_and_scoped(
    client: TestClient, keys: dict[str, str], app: FastAPI
) -> None:
    op, home = auth(keys["operator"]), auth(keys["homeowner"])
    got = client.get(BASE, headers=op).json()
    assert (got["bh_lockout_above_c"], got["power_cap_kw"], got["comfort_band_c"]) == (5.0, 7.0, 0)
    r = client.patch(BASE, json={"hp_lockout_below_c": 8.0}, headers=op)
    assert r.status_code == 422 and fields(r) == ["bh_lockout_above_c"]
    r = client.patch(BASE, json={"hp_min_kw": 4.0}, headers=op)
    assert r.status_code == 422 and fields(r) == ["hp_min_kw"]  # above p_hp_max_kw
    r = client.patch(BASE, json={"comfort_band_c": 5}, headers=home)
    assert r.status_code == 422 and fields(r) == ["comfort_band_c"]
    assert client.patch(BASE, json={"power_cap_kw": 3}, headers=home).status_code == 403
    r = client.patch(BASE, json={"comfort_band_c": 1.0}, headers=home)
    assert r.status_code == 200 and r.json()["comfort_band_c"] == 1.0
    r = client.patch(BASE, json={"hp_min_kw": 0.6, "power_cap_kw": None}, headers=op)
    assert r.status_code == 200 and r.json()["power_cap_kw"] is None
    with app.state.sessionmaker() as s:
        changed = [
            (e.setting, e.old_value, e.new_value) for e in list_audit(s, building_id="house-1")
        ]
    assert ("comfort_band_c", 0.0, 1.0) in changed and ("power_cap_kw", 7.0, None) in changed
    bad = {**BUILDING, "id": "h2", "power_cap_kw": 0.5, "hp_min_kw": 1.0}
    r = client.post("/v1/buildings", json=bad, headers=op)
    assert r.status_code == 422 and fields(r) == ["power_cap_kw"]
