"""The comfort floor in the service: the ``min_indoor_c`` setting over the API (operators
and homeowners, validated with 422s naming the field), the fallback and its schedule never
below it, backup allowed while a plan recovers to it, and reasons that never claim the
heat pump covers the load while the house is below its target at the heat pump's limit."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.units import HOUR_S as H
from service.actions import action_from_plan
from service.api.app import create_app
from service.core.clock import ManualClock
from service.core.settings import Settings
from service.core.timeutil import iso
from service.cycle.planning.explain import explain_plan
from service.db.models import Plan
from service.repo.audit import list_audit
from service.repo.plans import PlanStep, save_plan
from tests.helpers.api import BUILDING, auth

DAY = 1_705_276_800  # 2024-01-15 00:00 UTC
NOW = DAY + 10 * H + 600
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
    assert client.post("/v1/buildings", json=BUILDING, headers=auth(op)).status_code == 201
    return {"operator": op, "homeowner": make_key("homeowner", "house-1")}


def fields(response: Any) -> list[str]:
    assert response.headers["content-type"].startswith("application/problem+json")
    return [e["field"] for e in response.json().get("errors", [])]


def test_min_indoor_c_defaults_validates_and_homeowners_may_set_it(
    client: TestClient, keys: dict[str, str], app: FastAPI
) -> None:
    op, home = auth(keys["operator"]), auth(keys["homeowner"])
    assert client.get(BASE, headers=op).json()["min_indoor_c"] == 16.0
    r = client.patch(BASE, json={"min_indoor_c": 14.5}, headers=home)
    assert r.status_code == 200 and r.json()["min_indoor_c"] == 14.5
    for bad in (3.0, 30.0, "16"):
        r = client.patch(BASE, json={"min_indoor_c": bad}, headers=home)
        assert r.status_code == 422 and fields(r) == ["min_indoor_c"], r.text
    # The default schedule's nights are 18 °C: a floor above them is refused, with why.
    r = client.patch(BASE, json={"min_indoor_c": 19.0}, headers=op)
    assert r.status_code == 422 and fields(r) == ["min_indoor_c"]
    assert "lowest comfort-schedule setpoint (18 °C)" in r.json()["errors"][0]["rule"]
    r = client.patch(BASE, json={"min_indoor_c": None}, headers=op)  # null: the default
    assert r.status_code == 200 and r.json()["min_indoor_c"] == 16.0
    with app.state.sessionmaker() as s:
        changed = [
            (e.setting, e.old_value, e.new_value) for e in list_audit(s, building_id="house-1")
        ]
    assert ("min_indoor_c", 16.0, 14.5) in changed and ("min_indoor_c", 14.5, 16.0) in changed
    body = {**BUILDING, "id": "h2", "min_indoor_c": 12.0}
    r = client.post("/v1/buildings", json=body, headers=op)
    assert r.status_code == 201 and r.json()["min_indoor_c"] == 12.0
    body = {**BUILDING, "id": "h3", "min_indoor_c": 20.0, "comfort_schedule_c": [19.0] * 24}
    r = client.post("/v1/buildings", json=body, headers=op)
    assert r.status_code == 422 and fields(r) == ["min_indoor_c"]
    # Omitted, the default floor never exceeds the schedule: 16 °C, or its lowest setpoint.
    body = {**BUILDING, "id": "h4", "comfort_schedule_c": [14.0] * 6 + [21.0] * 18}
    r = client.post("/v1/buildings", json=body, headers=op)
    assert r.status_code == 201 and r.json()["min_indoor_c"] == 14.0


def test_fallback_and_its_schedule_never_go_below_the_floor(
    client: TestClient, keys: dict[str, str]
) -> None:
    home = auth(keys["homeowner"])
    assert client.patch(BASE, json={"min_indoor_c": 17.0}, headers=home).status_code == 200
    start, end = NOW // H * H, NOW // H * H + 6 * H
    body = {"start": iso(start), "end": iso(end), "setpoint_c": 10.0}
    assert client.post(f"{BASE}/away", json=body, headers=home).status_code == 201
    action = client.get(f"{BASE}/action", headers=home).json()
    assert action["source"] == "fallback"  # no plan stored
    assert action["setpoint_c"] == 17.0 and action["backup_allowed"]
    setpoints = [s["setpoint_c"] for s in action["fallback_schedule"]]
    assert len(setpoints) == 24 and min(setpoints) == 17.0
    assert setpoints[:6] == [17.0] * 6  # the 10 °C away target, raised to the floor
    assert max(setpoints) == 21.0  # the comfort schedule above the floor is untouched
    # A hold below the floor is held at the floor too.
    r = client.post(f"{BASE}/hold", json={"setpoint_c": 12.0}, headers=home)
    assert r.status_code == 201
    held = client.get(f"{BASE}/action", headers=home).json()
    assert held["source"] == "hold" and held["setpoint_c"] == 17.0


def _plan_row(first_t_in_c: float, p_bh_kw: float) -> Plan:
    steps = [
        {"ts": DAY + k * H, "p_hp_kw": 3.0, "p_bh_kw": p_bh_kw if k == 0 else 0.0,
         "t_in_c": first_t_in_c + 0.5 * k}
        for k in range(24)
    ]  # fmt: skip
    return Plan(
        building_id="house-1", hour_ts=DAY, source="mpc", setpoint_c=first_t_in_c,
        p_hp_kw=3.0, p_bh_kw=p_bh_kw, steps=steps, reason="r", param_version=1,
        generated_ts=DAY,
    )  # fmt: skip


def test_backup_is_allowed_while_the_plan_ends_the_hour_below_the_floor() -> None:
    assert not action_from_plan(_plan_row(15.0, 0.0)).backup_allowed  # no floor given
    assert action_from_plan(_plan_row(15.0, 0.0), 16.0).backup_allowed
    assert not action_from_plan(_plan_row(17.0, 0.0), 16.0).backup_allowed
    assert action_from_plan(_plan_row(17.0, 1.0), 16.0).backup_allowed


def test_a_stored_plan_below_the_floor_allows_backup_over_the_api(
    client: TestClient, keys: dict[str, str], app: FastAPI
) -> None:
    hour = NOW // H * H
    with app.state.sessionmaker() as s:
        save_plan(
            s, building_id="house-1", hour_ts=hour, source="mpc", setpoint_c=15.2,
            p_hp_kw=3.0, p_bh_kw=0.0,
            steps=[PlanStep(hour + k * H, 3.0, 0.0, 15.2 + 0.3 * k) for k in range(24)],
            reason="mpc plan", generated_ts=hour, param_version=None,
        )  # fmt: skip
        s.commit()
    action = client.get(f"{BASE}/action", headers=auth(keys["homeowner"])).json()
    assert action["source"] == "mpc" and action["backup_allowed"]


def _reason(x0: float, p_hp: float, p_bh: float, **context: Any) -> str:
    target = np.full(24, 21.0)
    u = np.zeros((24, 2))
    u[0] = (p_hp, p_bh)
    return explain_plan(
        hour_ts=DAY, x_c=np.full(24, x0 + 0.2), u_kw=u, target_c=target, x0_c=x0,
        p_hp_max_kw=3.0, timezone="UTC", **context,
    )  # fmt: skip


def test_reason_never_says_the_heat_pump_covers_the_load_below_target_at_its_limit() -> None:
    cold = _reason(15.3, 3.0, 0.0)
    assert "covers the load" not in cold and "at its limit" in cold
    locked = _reason(15.3, 3.0, 0.0, bh_locked=np.ones(24, dtype=bool))
    assert "covers the load" not in locked and "locked out" in locked
    below = _reason(15.3, 3.0, 0.0, min_indoor_c=16.0)
    assert "below the 16 °C comfort floor" in below
    # On target, or with the heat pump below its limit, the usual phrase stands.
    assert "covers the load" in _reason(20.9, 3.0, 0.0)
    assert "covers the load" in _reason(15.3, 2.0, 0.0)
