"""Per-weekday comfort schedules: the shared type, its wire form, the API (PATCH by the
homeowner, audited), the fallback schedule, the plan's targets and the simulator's clock."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.model.schedule import CLOCK_EPOCH_WEEKDAY, ComfortSchedule, ScheduleError
from controller.sim.closed_loop import Environment
from controller.sim.overrides import Override, OverrideSchedule
from controller.sim.weather import NOMINAL_YEAR, load_weather
from controller.units import HOUR_S as H
from service.api.app import create_app
from service.core.clock import ManualClock
from service.core.settings import Settings
from service.cycle.storage.inputs import comfort_targets
from service.repo.audit import list_audit
from service.repo.buildings import get_building
from tests.helpers.api import BUILDING, auth

DAY = 1_705_276_800  # Monday 2024-01-15 00:00 UTC
NOW = DAY + 10 * H + 600  # 11:10 in Berlin
BASE = "/v1/buildings/house-1"
WORK = [21.0 if 6 <= h < 22 else 18.0 for h in range(24)]
REST = [20.0 if 8 <= h < 23 else 17.0 for h in range(24)]
TUESDAY = [19.0] * 24


def test_the_clock_origin_is_a_sunday() -> None:
    import datetime

    assert datetime.date(NOMINAL_YEAR, 1, 1).weekday() == CLOCK_EPOCH_WEEKDAY == 6


def test_a_24_list_is_every_day_and_round_trips() -> None:
    s = ComfortSchedule.from_wire(WORK)
    assert not s.is_weekly and s.to_wire() == WORK and s == ComfortSchedule(tuple(WORK))
    same = ComfortSchedule.from_wire({"weekdays": WORK, "weekend": WORK})
    assert same == s and same.to_wire() == WORK  # seven equal days are one day


def test_weekday_and_weekend_profiles() -> None:
    s = ComfortSchedule.from_wire({"weekdays": WORK, "weekend": REST, "tue": TUESDAY})
    wire = s.to_wire()
    assert isinstance(wire, dict) and list(wire) == ["mon", "tue", "wed", "thu", "fri", "sat",
                                                     "sun"]  # fmt: skip
    assert wire["tue"] == TUESDAY and wire["sat"] == REST and wire["fri"] == WORK
    assert ComfortSchedule.from_wire(wire) == s
    # t_h = 0 is Sunday 00:00: hour 7 of Sunday is REST[7], of Monday WORK[7].
    got = s.at_hours([7.0, 24 + 7.0, 48 + 7.0, 6 * 24 + 7.0, 7 * 24 + 7.0])
    assert got.tolist() == [REST[7], WORK[7], TUESDAY[7], REST[7], REST[7]]
    import pandas as pd

    stamps = pd.DatetimeIndex(["2024-01-15 07:30", "2024-01-16 07:30", "2024-01-20 07:30"])
    assert s.at(stamps).tolist() == [WORK[7], TUESDAY[7], REST[7]]
    assert s.at_local([0, 5], [7, 7]).tolist() == [WORK[7], REST[7]]


@pytest.mark.parametrize(
    ("wire", "words"),
    [
        ({"weekdays": WORK}, "no targets for sat, sun"),
        ({"weekdays": WORK, "weekend": REST, "holiday": REST}, "unknown key"),
        ({"weekdays": WORK, "weekend": REST[:23]}, "schedule.sat: need 24"),
        ({"weekdays": WORK, "weekend": [40.0] * 24}, "[5, 35]"),
        ("21", "24 hourly targets"),
    ],
)
def test_malformed_schedules_say_why(wire: Any, words: str) -> None:
    with pytest.raises(ScheduleError, match=words.replace("[", r"\[").replace("]", r"\]")):
        ComfortSchedule.from_wire(wire)


def test_simulator_forecast_and_overrides_see_the_weekday() -> None:
    s = ComfortSchedule.from_wire({"weekdays": WORK, "weekend": REST})
    env = Environment(load_weather(), s)
    # Day 2 (Monday 2 January 2023), 06:00: the hour ending 07:00 is a workday's 21 °C.
    monday_6h = 24.0 + 6.0
    assert env.hourly_forecast(monday_6h, 1).x_target_c[0] == WORK[7]
    assert env.hourly_forecast(6.0, 1).x_target_c[0] == REST[7]  # Sunday
    wrapped = OverrideSchedule.wrap(s, holds=[Override(30.0, 31.0, 25.0)])
    assert wrapped.weekly_c == s.weekly_c
    assert wrapped.at_hours([6.5, 30.5]).tolist() == [REST[6], 25.0]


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
    return {"operator": op, "homeowner": make_key("homeowner", "house-1"),
            "gateway": make_key("gateway", "house-1")}  # fmt: skip


def test_homeowner_patches_a_weekly_schedule_audited_and_used(
    client: TestClient, keys: dict[str, str], app: FastAPI
) -> None:
    home = auth(keys["homeowner"])
    body = {"comfort_schedule_c": {"weekdays": WORK, "weekend": REST, "tue": TUESDAY}}
    r = client.patch(BASE, json=body, headers=home)
    assert r.status_code == 200, r.text
    assert r.json()["comfort_schedule_c"]["tue"] == TUESDAY
    assert (
        client.get(BASE, headers=auth(keys["operator"])).json()["comfort_schedule_c"]["sun"] == REST
    )
    fallback = client.get(f"{BASE}/action", headers=home).json()["fallback_schedule"]
    by_ts = {f["ts"]: f["setpoint_c"] for f in fallback}
    # Berlin is UTC+1: Tuesday 07:00 local is 06:00 UTC, Monday 21:00 local 20:00 UTC.
    assert by_ts["2024-01-16T06:00:00Z"] == TUESDAY[7]
    assert by_ts["2024-01-15T20:00:00Z"] == WORK[21]
    with app.state.sessionmaker() as s:
        b = get_building(s, building_id="house-1")
        hours = np.array([DAY + 5 * H + k * 24 * H for k in range(7)], dtype=np.int64)
        assert comfort_targets(b, hours).tolist() == [WORK[6], TUESDAY[6], WORK[6], WORK[6],
                                                       WORK[6], REST[6], REST[6]]  # fmt: skip
        entries = list_audit(s, building_id="house-1", setting="comfort_schedule_c")
    assert len(entries) == 1 and entries[0].new_value["tue"] == TUESDAY
    assert isinstance(entries[0].old_value, list) and len(entries[0].old_value) == 24
    # Back to one day for all: the 24-list form still works and is echoed as a list.
    r = client.patch(BASE, json={"comfort_schedule_c": WORK}, headers=home)
    assert r.status_code == 200 and r.json()["comfort_schedule_c"] == WORK


@pytest.mark.parametrize(
    ("schedule", "words"),
    [
        (None, "not null"),
        ({"weekdays": WORK}, "sat, sun"),
        ([21.0] * 23, "24"),
        ([69.8] * 24, "°F"),
    ],
)
def test_bad_schedules_are_refused_naming_the_field(
    client: TestClient, keys: dict[str, str], schedule: Any, words: str
) -> None:
    r = client.patch(BASE, json={"comfort_schedule_c": schedule}, headers=auth(keys["homeowner"]))
    assert r.status_code in (400, 422), r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    errors = r.json()["errors"]
    assert all(e["field"].startswith("comfort_schedule_c") for e in errors)
    assert any(words in str(e) for e in errors), errors


def test_a_gateway_may_not_change_the_schedule(client: TestClient, keys: dict[str, str]) -> None:
    r = client.patch(BASE, json={"comfort_schedule_c": WORK}, headers=auth(keys["gateway"]))
    assert r.status_code == 403


def test_create_with_a_weekly_schedule(client: TestClient, keys: dict[str, str]) -> None:
    body = {**BUILDING, "id": "h2", "comfort_schedule_c": {"weekdays": WORK, "weekend": REST}}
    r = client.post("/v1/buildings", json=body, headers=auth(keys["operator"]))
    assert r.status_code == 201, r.text
    assert r.json()["comfort_schedule_c"]["mon"] == WORK


def test_closed_loop_and_house_files_take_a_weekly_schedule() -> None:
    import json

    from controller.sim.closed_loop import run_closed_loop
    from controller.sim.house import example_house_path, house_from_dict
    from controller.sim.simulator import TrueHouse
    from controller.sim.thermostat import ThermostatController

    raw = json.loads(example_house_path().read_text())
    raw["schedule"] = {"weekdays": WORK, "weekend": REST}
    house = house_from_dict(raw)
    assert house.schedule.is_weekly
    truth = TrueHouse.from_houses([house])
    env = Environment(load_weather(), house.schedule)
    # 1 January 2023 is a Sunday: day 1 runs on the weekend profile, day 2 on a workday's.
    result = run_closed_loop(truth, env, ThermostatController(truth.u_max_kw), 1, 2)
    at_7h = result.target_c[[7 * 12, (24 + 7) * 12]]
    assert at_7h.tolist() == [REST[7], WORK[7]]
