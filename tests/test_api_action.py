"""GET …/action: stored plans, the comfort-schedule fallback, ETag/304, Cache-Control."""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any
from zoneinfo import ZoneInfo

import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.units import HOUR_S
from controller.units import HOUR_S as H
from service.actions import comfort_setpoint_c, fallback_action
from service.db.models import Building
from service.plan_events import notify_plans_changed
from service.repo.params import add_param_version
from service.repo.plans import PlanStep, save_plan
from tests.helpers.api import auth

URL = "/v1/buildings/house-1/action"
NOW_H = int(time.time()) // HOUR_S * HOUR_S


def iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


@pytest.fixture
def gw(make_key: Any, building: dict[str, Any]) -> dict[str, str]:
    return auth(make_key("gateway", "house-1"))


def _store_plan(app: FastAPI, hour: int, setpoint: float, p_bh: float = 0.0) -> None:
    with app.state.sessionmaker() as s:
        save_plan(
            s, building_id="house-1", hour_ts=hour, source="mpc", setpoint_c=setpoint,
            p_hp_kw=1.2, p_bh_kw=p_bh,
            steps=[PlanStep(hour + k * HOUR_S, 1.2, p_bh, setpoint) for k in range(24)],
            reason="mpc plan", generated_ts=hour + 5, param_version=1,
        )  # fmt: skip
        s.commit()
    notify_plans_changed(["house-1"])  # as every plan writer does after its commit


def test_fallback_follows_the_local_comfort_schedule(
    client: TestClient, gw: dict[str, str]
) -> None:
    # 2024-01-15 05:30 UTC is 06:30 in Berlin (UTC+1): day setpoint, 21 °C.
    at = "2024-01-15T05:30:00Z"
    body = client.get(URL, headers=gw, params={"at": at}).json()
    assert body["source"] == "fallback" and body["setpoint_c"] == 21.0
    assert body["valid_from"] == "2024-01-15T05:00:00Z"
    assert body["valid_until"] == "2024-01-15T06:00:00Z"
    assert body["p_hp_kw"] is None and body["backup_allowed"] is True
    assert body["hvac_mode"] == "heat" and "no parameters" in body["reason"]
    assert len(body["plan"]) == 24
    # 04:00 UTC = 05:00 Berlin: night setpoint; 21:00 UTC = 22:00 Berlin: night again.
    setpoints = [step["t_in_c"] for step in body["plan"]]
    assert setpoints[0] == 21.0 and setpoints[16] == 18.0 and setpoints[15] == 21.0
    earlier = client.get(URL, headers=gw, params={"at": "2024-01-15T04:59:59Z"}).json()
    assert earlier["setpoint_c"] == 18.0


def test_stored_plan_is_served_and_replaced(
    client: TestClient, app: FastAPI, gw: dict[str, str]
) -> None:
    _store_plan(app, NOW_H, 20.5)
    body = client.get(URL, headers=gw).json()  # default: now
    assert body["source"] == "mpc" and body["setpoint_c"] == 20.5
    assert body["p_hp_kw"] == 1.2 and body["backup_allowed"] is False
    assert body["generated_at"] == iso(NOW_H + 5) and body["param_version"] == 1
    assert body["plan"][1] == {
        "ts": iso(NOW_H + HOUR_S),
        "p_hp_kw": 1.2,
        "p_bh_kw": 0.0,
        "t_in_c": 20.5,
    }
    _store_plan(app, NOW_H, 22.0, p_bh=2.0)
    again = client.get(URL, headers=gw).json()
    assert again["setpoint_c"] == 22.0 and again["backup_allowed"] is True
    # The next hour has no plan: fallback, and the reason says which hour.
    with app.state.sessionmaker() as s:
        theta = {"C": 5.0, "R_m": 1.0, "R_out": 8.0, "T_m": 20.0, "eta": 0.95, "alpha": 3.0}
        add_param_version(s, building_id="house-1", theta_state=theta, reason="t")
        s.commit()
    # Beyond the carry-over window (3 h by default) no earlier plan serves: fallback, and
    # the reason says which hour.
    late = NOW_H + 4 * HOUR_S
    nxt = client.get(URL, headers=gw, params={"at": iso(late)}).json()
    assert nxt["source"] == "fallback" and iso(late) in nxt["reason"]


def test_hour_without_its_own_plan_is_carried_over_from_the_last_plan(
    client: TestClient, app: FastAPI, gw: dict[str, str]
) -> None:
    # The cycle for an hour runs a few minutes into it; until then the previous plan's
    # step for that hour serves, with the setpoint a thermostat needs to realise it: a
    # partial power tracks the planned end-of-hour temperature, rounded to 0.5 °C.
    with app.state.sessionmaker() as s:
        steps = [
            PlanStep(NOW_H + k * HOUR_S, 1.0 + 0.1 * k, 0.0, 20.0 + 0.1 * k) for k in range(24)
        ]
        save_plan(
            s, building_id="house-1", hour_ts=NOW_H, source="mpc", setpoint_c=20.0,
            p_hp_kw=1.0, p_bh_kw=0.0, steps=steps, reason="pre-heating", generated_ts=NOW_H,
        )  # fmt: skip
        s.commit()
    body = client.get(URL, headers=gw, params={"at": iso(NOW_H + 2 * HOUR_S + 60)}).json()
    assert body["source"] == "mpc"
    assert body["valid_from"] == iso(NOW_H + 2 * HOUR_S) and body["valid_until"] == iso(
        NOW_H + 3 * HOUR_S
    )
    assert body["setpoint_c"] == 20.0 and body["p_hp_kw"] == pytest.approx(1.2)
    assert body["plan"][0]["ts"] == iso(NOW_H + 2 * HOUR_S) and len(body["plan"]) == 22
    assert body["reason"].startswith(f"from the plan made for {iso(NOW_H)}")
    assert len(body["fallback_schedule"]) == 24
    # Three hours on is the last one carried over; four hours on falls back.
    assert (
        client.get(URL, headers=gw, params={"at": iso(NOW_H + 3 * HOUR_S)}).json()["source"]
        == "mpc"
    )
    assert (
        client.get(URL, headers=gw, params={"at": iso(NOW_H + 4 * HOUR_S)}).json()["source"]
        == "fallback"
    )


def test_etag_and_cache_control(client: TestClient, app: FastAPI, gw: dict[str, str]) -> None:
    first = client.get(URL, headers=gw)
    etag = first.headers["etag"]
    assert "max-age=60" in first.headers["cache-control"]
    same = client.get(URL, headers={**gw, "If-None-Match": etag})
    assert same.status_code == 304 and same.content == b"" and same.headers["etag"] == etag
    assert client.get(URL, headers={**gw, "If-None-Match": f'W/{etag}, "x"'}).status_code == 304
    _store_plan(app, NOW_H, 19.0)
    changed = client.get(URL, headers={**gw, "If-None-Match": etag})
    assert changed.status_code == 200 and changed.headers["etag"] != etag


def test_bad_at_is_422(client: TestClient, gw: dict[str, str]) -> None:
    response = client.get(URL, headers=gw, params={"at": "2024-01-15T05:30:00"})
    assert response.status_code == 422
    assert response.json()["errors"][0]["field"] == "at"


def test_fallback_across_dst_uses_local_hours() -> None:
    # Setpoints 0–23 °C mark the local hours; no comfort floor lifts them.
    b = Building(
        id="x", timezone="America/New_York", comfort_schedule_c=list(range(24)), min_indoor_c=0.0
    )
    # 2024-03-10 is the spring-forward day: 07:00 UTC is 03:00 EDT (02:00 does not exist).
    ts = int(datetime(2024, 3, 10, 7, tzinfo=UTC).timestamp())
    assert comfort_setpoint_c(b, ts) == 3.0
    assert comfort_setpoint_c(b, ts - HOUR_S) == 1.0
    action = fallback_action(b, at_ts=ts + 1800, reason="r")
    local = [datetime.fromtimestamp(s.ts, ZoneInfo(b.timezone)).hour for s in action.plan]
    assert [s.t_in_c for s in action.plan] == [float(h) for h in local]
    assert action.valid_from == ts and action.generated_at == ts


def test_setpoints_are_served_rounded_to_the_configured_step(
    client: TestClient, app: FastAPI, gw: dict[str, str]
) -> None:
    _store_plan(app, NOW_H, 20.683)
    body = client.get(URL, headers=gw, params={"at": iso(NOW_H + 60)}).json()
    assert body["setpoint_c"] == 20.5  # BLDGCTL_SETPOINT_STEP_C, default 0.5 °C
    assert all(s["setpoint_c"] * 2 == round(s["setpoint_c"] * 2) for s in body["fallback_schedule"])
    assert body["plan"][0]["t_in_c"] == 20.683  # the plan itself is as planned
    app.state.settings = app.state.settings.model_copy(update={"setpoint_step_c": 0.0})
    raw = client.get(URL, headers=gw, params={"at": iso(NOW_H + 60)}).json()
    assert raw["setpoint_c"] == 20.683


def test_a_carried_over_hour_serves_the_setpoint_that_realises_it(
    client: TestClient, app: FastAPI, gw: dict[str, str]
) -> None:
    # Hour 1 coasts (no power, 21.4 → 20.3 °C), hour 2 pre-heats at the 3 kW limit.
    powers = [1.0, 0.0, 3.0] + [1.0] * 21
    temps = [21.4, 20.3, 21.6] + [21.0] * 21
    with app.state.sessionmaker() as s:
        steps = [PlanStep(NOW_H + k * H, powers[k], 0.0, temps[k]) for k in range(24)]
        save_plan(
            s, building_id="house-1", hour_ts=NOW_H, source="mpc", setpoint_c=21.4,
            p_hp_kw=1.0, p_bh_kw=0.0, steps=steps, reason="plan", generated_ts=NOW_H,
        )  # fmt: skip
        s.commit()
    coast = client.get(URL, headers=gw, params={"at": iso(NOW_H + H + 60)}).json()
    assert coast["setpoint_c"] == 20.0 and coast["hvac_mode"] == "off"  # below 20.3 all hour
    boost = client.get(URL, headers=gw, params={"at": iso(NOW_H + 2 * H + 60)}).json()
    assert boost["setpoint_c"] == 22.5 and boost["backup_allowed"] is False
