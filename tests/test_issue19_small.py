"""Issue #19's small things: what a person reads in a reason, a count or an error message.

- a carried-over answer's reason describes the step it serves, not the older plan's first
  hour (whose backup power may differ);
- the dashboard's fallback-event count starts with the building's history, also when
  that history is older than the building row (the demo's simulated clock);
- a timestamp without an offset is refused with an example of one;
- a kW value that is a plausible reading in W says so.
"""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any

import pytest
from fastapi import FastAPI
from sqlalchemy.orm import Session
from starlette.testclient import TestClient

from controller.units import HOUR_S as H
from service.core.units import kilowatt_problem
from service.dashboard.history import fallback_events
from service.repo.buildings import create_building
from service.repo.plans import PlanStep, save_plan
from service.repo.telemetry import add_samples
from tests.helpers.api import auth

NOW_H = int(time.time()) // H * H


def iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


@pytest.fixture
def gw(make_key: Any, building: dict[str, Any]) -> dict[str, str]:
    return auth(make_key("gateway", "house-1"))


def test_carried_over_reason_names_the_served_backup_power(
    client: TestClient, app: FastAPI, gw: dict[str, str]
) -> None:
    # The plan's first hour runs the backup at 2.5 kW; its step two hours on runs none.
    steps = [PlanStep(NOW_H + k * H, 2.0, 2.5 if k == 0 else 0.0, 20.0) for k in range(24)]
    with app.state.sessionmaker() as s:
        save_plan(
            s, building_id="house-1", hour_ts=NOW_H, source="mpc", setpoint_c=20.0,
            p_hp_kw=2.0, p_bh_kw=2.5, steps=steps, generated_ts=NOW_H,
            reason="heat pump at 2.0 kW: recovering; backup heater at 2.5 kW: sharing the load",
        )  # fmt: skip
        s.commit()
    first = client.get("/v1/buildings/house-1/action", headers=gw, params={"at": iso(NOW_H)})
    assert "2.5 kW" in first.json()["reason"]  # the plan's own hour keeps its reason
    body = client.get(
        "/v1/buildings/house-1/action", headers=gw, params={"at": iso(NOW_H + 2 * H + 60)}
    ).json()
    assert body["source"] == "mpc" and body["p_bh_kw"] == 0.0
    assert body["reason"].startswith(f"from the plan made for {iso(NOW_H)}")
    assert "2.5" not in body["reason"]
    assert "heat pump at 2.0 kW" in body["reason"] and "backup off" in body["reason"]


def test_fallback_events_count_history_older_than_the_building_row(session: Session) -> None:
    # The demo creates its building at the wall clock and fills it with simulated hours
    # from another year: the window must count those hours, not 0 of 0.
    sim_start = int(datetime(2024, 1, 10, tzinfo=UTC).timestamp())
    create_building(
        session, building_id="sim", name="Simulated", timezone="UTC", p_hp_max_kw=3.0,
        p_bh_max_kw=0.0, created_ts=NOW_H,
    )  # fmt: skip
    add_samples(
        session, building_id="sim", received_ts=NOW_H,
        samples=[(sim_start + 300 * k, 20.0, 0.0, 0.0, 1.0, 0.0, False) for k in range(12 * 48)],
    )  # fmt: skip
    mpc_hours = range(sim_start + 24 * H, sim_start + 48 * H, H)
    for hour in mpc_hours:
        save_plan(
            session, building_id="sim", hour_ts=hour, source="mpc", setpoint_c=20.0,
            p_hp_kw=1.0, p_bh_kw=0.0, steps=[PlanStep(hour, 1.0, 0.0, 20.0)], reason="t",
            generated_ts=hour,
        )  # fmt: skip
    session.commit()
    from service.repo.buildings import get_building

    building = get_building(session, building_id="sim")
    events = fallback_events(
        session, building=building, start_ts=sim_start - 24 * H, end_ts=sim_start + 48 * H
    )
    assert events["hours"] == 48 and events["mpc_hours"] == 24 and events["fallback_hours"] == 24
    assert events["from"].startswith("2024-01-10T00:00:00")
    # A building without earlier history still starts at its creation.
    create_building(
        session, building_id="new", name="New", timezone="UTC", p_hp_max_kw=3.0,
        p_bh_max_kw=0.0, created_ts=NOW_H - 5 * H,
    )  # fmt: skip
    new = get_building(session, building_id="new")
    assert (
        fallback_events(session, building=new, start_ts=NOW_H - 48 * H, end_ts=NOW_H)["hours"] == 5
    )


@pytest.mark.parametrize(
    ("method", "url", "kwargs"),
    [
        ("get", "/v1/buildings/house-1/action", {"params": {"at": "2024-01-15T05:30:00"}}),
        ("post", "/v1/buildings/house-1/hold",
         {"json": {"setpoint_c": 21.0, "end": "2099-01-15T05:00:00"}}),
    ],
)  # fmt: skip
def test_timestamp_without_offset_names_an_example(
    client: TestClient, make_key: Any, building: dict[str, Any], method: str, url: str,
    kwargs: dict[str, Any],
) -> None:  # fmt: skip
    headers = auth(make_key("operator"))
    response = getattr(client, method)(url, headers=headers, **kwargs)
    assert response.status_code == 422, response.text
    errors = response.json()["errors"]
    assert errors[0]["field"] in ("at", "end")
    rule = errors[0]["rule"]
    assert "UTC offset" in rule and "2024-01-15T06:00:00Z" in rule
    assert "timezone info" not in response.text


def test_watts_in_a_kw_field_are_named_so(client: TestClient, gw: dict[str, str]) -> None:
    ts = NOW_H - H
    sample = {"ts": iso(ts), "t_in_c": 20.0, "t_out_c": 0.0, "q_sol_wm2": 0.0,
              "p_hp_kw": 1500.0, "p_bh_kw": 0.0}  # fmt: skip
    out = client.post("/v1/buildings/house-1/telemetry", json={"samples": [sample]}, headers=gw)
    assert out.status_code == 200, out.text
    rejection = out.json()["rejections"][0]
    assert rejection["field"] == "samples[0].p_hp_kw"
    assert "limit of 3 kW" in rejection["reason"]
    assert "looks like watts" in rejection["reason"] and "1.5 kW" in rejection["reason"]


def test_kilowatt_problem_only_hints_watts_where_they_fit() -> None:
    assert kilowatt_problem(2.9, 3.0) is None
    assert "watts" not in (kilowatt_problem(3.5, 3.0) or "")  # just over: not watts
    assert "watts" in (kilowatt_problem(2900.0, 3.0) or "")
    assert "watts" not in (kilowatt_problem(9000.0, 3.0) or "")  # 9 kW: too much either way


def test_plan_view_carries_the_homes_now_and_settings(
    client: TestClient, make_key: Any, gw: dict[str, str]
) -> None:
    # The homeowner's page reads everything it shows from endpoints a homeowner key may
    # use: the plan view carries the newest indoor reading and the comfort settings.
    home = auth(make_key("homeowner", "house-1"))
    url = "/v1/dashboard/buildings/house-1/plan"
    empty = client.get(url, headers=home).json()
    assert (empty["t_in_now_c"], empty["sample_at"]) == (None, None)
    samples = [
        {"ts": iso(NOW_H - H + 300 * k), "t_in_c": 19.0 + 0.1 * k, "t_out_c": 2.0,
         "q_sol_wm2": 0.0, "p_hp_kw": 1.0, "p_bh_kw": 0.0}
        for k in range(3)
    ]  # fmt: skip
    assert client.post("/v1/buildings/house-1/telemetry", json={"samples": samples},
                       headers=gw).json()["accepted"] == 3  # fmt: skip
    patched = client.patch("/v1/buildings/house-1", json={"comfort_band_c": 0.5}, headers=home)
    assert patched.status_code == 200, patched.text
    view = client.get(url, headers=home).json()
    assert view["t_in_now_c"] == pytest.approx(19.2) and view["t_out_now_c"] == 2.0
    assert view["sample_at"] == iso(NOW_H - H + 600)
    assert view["comfort_band_c"] == 0.5 and len(view["comfort_schedule_c"]) == 24
    assert "min_indoor_c" in view  # None until the daemon has a comfort floor
