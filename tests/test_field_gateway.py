"""Field conditions through the API: the virtual gateway's forecast errors, lost rows,
outages (running the last fallback_schedule) and setpoint-only mode."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from numpy.testing import assert_allclose

from controller.sim.field import (
    FieldConditions,
    ForecastErrors,
    GatewayOutages,
    LostSamples,
    SensorFaults,
)
from controller.sim.house import House, load_house
from controller.sim.thermostat import ThermostatController
from controller.sim.weather import WeatherYear, load_weather
from service.demo.gateway_loop import VirtualGateway
from service.demo.house import HOUR_S, SimulatedHouse, day_start_ts
from service.demo.setup import create_demo_building, create_demo_keys, post_thermostat_history
from service.demo.transport import in_process_client
from service.repo.plans import PlanStep, save_plan

DAY_S = 86_400


@pytest.fixture(scope="module")
def weather() -> WeatherYear:
    return load_weather("greensboro")


@pytest.fixture(scope="module")
def house() -> House:
    return load_house()


@pytest.fixture
def api(app: FastAPI) -> Iterator[httpx.Client]:
    with in_process_client(app) as client:
        yield client


def _outage_day(weather: WeatherYear, outages: GatewayOutages) -> tuple[int, list[int]]:
    """A day (of days 10–40) with a whole outage inside it, and the outage's hours (ts)."""
    for day in range(10, 40):
        start = day_start_ts(weather, day)
        cut = [
            start + h * HOUR_S
            for h in range(24)
            if outages.active((start + h * HOUR_S - day_start_ts(weather, 1)) / HOUR_S)
        ]
        if len(cut) == outages.duration_h and cut[0] > start + HOUR_S:
            return day, cut
    raise AssertionError("no day with a whole outage")


def test_outage_runs_the_fallback_schedule_and_posts_afterwards(
    app: FastAPI, api: httpx.Client, house: House, weather: WeatherYear
) -> None:
    outages = GatewayOutages(seed=11)
    day, cut = _outage_day(weather, outages)
    create_demo_building(app.state.sessionmaker, house, building_id="f1")
    keys = create_demo_keys(app.state.sessionmaker, "f1")
    field = FieldConditions(outages=outages, lost=LostSamples(seed=3))
    sim = SimulatedHouse(house, weather, day_start_ts(weather, day), field=field)
    gateway = VirtualGateway(api, sim, key=keys.gateway, building_id="f1", field=field)
    requests: list[int] = []
    gateway.run_until(cut[0])
    requests.append(gateway.stats.requests)
    gateway.run_until(cut[-1] + HOUR_S - 300)  # the outage's last step
    requests.append(gateway.stats.requests)
    assert requests[0] == requests[1]  # no request at all while cut off
    gateway.run_until(sim.start_ts + DAY_S)
    assert gateway.stats.steps["outage"] == 12 * len(cut)
    assert all(gateway.stats.hour_source[h] == "outage" for h in cut)
    # Every row that was not lost reached the daemon, the outage's ones after it.
    assert gateway.stats.posted + gateway.stats.lost == 288
    assert gateway.stats.accepted == gateway.stats.posted and 0 < gateway.stats.lost < 30
    # Meanwhile the local thermostat followed the comfort schedule (the fallback's).
    steps = [(t - sim.start_ts) // 300 for t in range(cut[0], cut[-1] + HOUR_S, 300)]
    target = np.array([sim.schedule_target_c(sim.start_ts + 300 * k) for k in steps])
    gap = np.array(sim.record.t_in_c)[steps] - target
    assert gap.min() > -0.5 and np.abs(gap[:12]).mean() < 0.3  # heated to it, never below


def test_setpoint_gateway_lets_the_thermostat_follow_setpoint_c(
    app: FastAPI, api: httpx.Client, house: House, weather: WeatherYear
) -> None:
    create_demo_building(app.state.sessionmaker, house, building_id="f2")
    keys = create_demo_keys(app.state.sessionmaker, "f2")
    sim = SimulatedHouse(house, weather, day_start_ts(weather, 15))
    h0 = sim.start_ts
    with app.state.sessionmaker() as s:
        save_plan(
            s, building_id="f2", hour_ts=h0, source="mpc", setpoint_c=22.5, p_hp_kw=1.0,
            p_bh_kw=0.0, steps=[PlanStep(h0 + k * HOUR_S, 1.0, 0.0, 21.0) for k in range(24)],
            reason="test", generated_ts=h0, param_version=None,
        )  # fmt: skip
        s.commit()
    field = FieldConditions(gateway="setpoint")
    twin = SimulatedHouse(house, weather, h0)
    gateway = VirtualGateway(api, sim, key=keys.gateway, building_id="f2", field=field)
    gateway.run_until(h0 + HOUR_S)
    assert gateway.stats.steps == {"setpoint": 12}
    # The same house under its thermostat at 22.5 °C, backup held off (not allowed).
    thermostat = ThermostatController(twin.u_max_kw)
    for _ in range(12):
        p_hp, _p_bh = thermostat.act(twin.observation(22.5))
        twin.step(float(p_hp[0]), 0.0)
    assert_allclose(sim.record.p_hp_kw, twin.record.p_hp_kw, rtol=0, atol=1e-12)
    assert sim.record.p_bh_kw == [0.0] * 12 and max(sim.record.p_hp_kw) == 3.0


def test_posted_forecast_and_history_carry_the_field_faults(
    app: FastAPI, api: httpx.Client, house: House, weather: WeatherYear
) -> None:
    create_demo_building(app.state.sessionmaker, house, building_id="f3")
    keys = create_demo_keys(app.state.sessionmaker, "f3")
    errors = ForecastErrors(seed=4)
    field = FieldConditions(forecast=errors, sensor=SensorFaults(seed=1), lost=LostSamples(seed=2))
    sim = SimulatedHouse(house, weather, day_start_ts(weather, 15), field=field)
    gateway = VirtualGateway(api, sim, key=keys.gateway, building_id="f3", field=field)
    post_thermostat_history(gateway, sim.start_ts + DAY_S)
    assert 0 < 288 - gateway.stats.accepted < 30  # lost rows never arrive
    op = {"Authorization": f"Bearer {keys.operator}"}
    rows = api.get("/v1/buildings/f3/telemetry", headers=op).json()["samples"]
    t_in = np.array([r["t_in_c"] for r in rows])
    assert_allclose(t_in * 10, np.round(t_in * 10), atol=1e-6)  # 0.1 °C resolution
    hour = sim.start_ts + DAY_S
    gateway.post_forecast(hour)
    got = api.get(
        "/v1/buildings/f3/forecast", params={"at": "2023-01-16T05:00:00Z"},
        headers={"Authorization": f"Bearer {keys.gateway}"},
    ).json()["hours"]  # fmt: skip
    perfect = sim.hourly_forecast(hour, 26)
    dt_out, _ = errors.draw(sim.t_h(hour), 26)
    assert_allclose(
        [h["t_out_c"] for h in got[:24]],
        [p[1] + d for p, d in zip(perfect, dt_out, strict=True)][:24],
        atol=1e-9,
    )
