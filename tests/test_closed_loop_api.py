"""The closed loop through the HTTP API: a simulated house behind the virtual gateway posts
telemetry and forecasts, the hourly cycle runs via ``POST …/cycle``, the house applies
``/action``. Also the gateway's pieces: the chunked house against the closed-loop runner,
the fallback thermostat, held plans, and the in-process transport."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from numpy.testing import assert_allclose

from controller.closed_loop import run_closed_loop
from controller.house import House, load_house
from controller.kpis import CostWeights, compute_kpis
from controller.thermostat import ThermostatController
from controller.weather import WeatherYear, day_start_h, load_weather
from service.demo.counterfactual import Twin
from service.demo.gateway_loop import GatewayError, VirtualGateway
from service.demo.house import HOUR_S, SimulatedHouse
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


def _quiet(house: House) -> House:
    """The house without sensor noise: runs become exactly reproducible."""
    options = dataclasses.replace(house.simulator, sensor_noise_std_c=0.0)
    return dataclasses.replace(house, simulator=options)


def _day_ts(sim: SimulatedHouse, day: int) -> int:
    return sim.epoch_ts + int(day_start_h(day) * HOUR_S)


def _house_at(house: House, weather: WeatherYear, day: int, **kw: Any) -> SimulatedHouse:
    probe = SimulatedHouse(house, weather, 0)
    return SimulatedHouse(house, weather, _day_ts(probe, day), **kw)


def test_chunked_house_matches_the_closed_loop_runner(house: House, weather: WeatherYear) -> None:
    quiet = _quiet(house)
    sim = _house_at(quiet, weather, 20, chunk_steps=100)  # chunks end mid-day on purpose
    twin = Twin(sim, ThermostatController(sim.u_max_kw))
    twin.run_until(sim.start_ts + 2 * DAY_S)
    ref = run_closed_loop(sim.truth, sim.env, ThermostatController(sim.u_max_kw), 20, 2)
    assert_allclose(sim.record.t_in_c, ref.t_in_c[0], rtol=0, atol=1e-9)
    assert_allclose(sim.record.p_bh_kw, ref.p_bh_kw[0], rtol=0, atol=1e-12)
    weights = CostWeights()
    assert_allclose(twin.kpis(weights).cost_usd, compute_kpis(ref, weights).cost_usd, rtol=1e-12)
    # A fork carries the mass node: it continues exactly like the original would.
    fork = sim.fork()
    for s in (sim, fork):
        for _ in range(30):
            s.step(1.0, 0.5)
    assert_allclose(fork.record.t_in_c, sim.record.t_in_c[-31:], rtol=0, atol=1e-12)
    assert fork.true_state.shape == (2,)


@pytest.fixture
def api(app: FastAPI) -> Iterator[httpx.Client]:
    with in_process_client(app) as client:
        yield client


def test_fallback_gateway_is_the_thermostat(
    app: FastAPI, api: httpx.Client, house: House, weather: WeatherYear
) -> None:
    """Without plans the daemon answers the comfort schedule and the gateway's local
    thermostat reproduces the existing controller step for step."""
    quiet = _quiet(house)
    create_demo_building(app.state.sessionmaker, quiet, building_id="b1")
    keys = create_demo_keys(app.state.sessionmaker, "b1")
    sim = _house_at(quiet, weather, 15)
    gateway = VirtualGateway(api, sim, key=keys.gateway, building_id="b1", post_every_steps=12)
    gateway.run_until(sim.start_ts + DAY_S)
    assert gateway.stats.steps == {"fallback": 288}
    assert gateway.stats.accepted == gateway.stats.posted == 288 and gateway.stats.rejected == 0
    ref = run_closed_loop(sim.truth, sim.env, ThermostatController(sim.u_max_kw), 15, 1)
    assert_allclose(sim.record.p_hp_kw, ref.p_hp_kw[0], rtol=0, atol=1e-12)
    assert_allclose(sim.record.t_in_c, ref.t_in_c[0], rtol=0, atol=1e-12)
    # What the daemon stored is what the house measured, and the forecast is posted.
    op = {"Authorization": f"Bearer {keys.operator}"}
    hourly = api.get("/v1/buildings/b1/telemetry", params={"resolution": "hourly"}, headers=op)
    hours = hourly.json()["hours"]
    assert len(hours) == 24 and all(h["coverage"] == 1.0 for h in hours)
    assert_allclose(hours[5]["p_hp_kw"], np.mean(sim.record.p_hp_kw[60:72]), rtol=1e-9)
    forecast = api.get(
        "/v1/buildings/b1/forecast",
        params={"at": "2023-01-15T23:00:00Z"},
        headers={"Authorization": f"Bearer {keys.gateway}"},
    ).json()
    assert forecast["hours"][0]["source"] == "forecast"
    expected = sim.hourly_forecast(sim.start_ts + 18 * HOUR_S, 1)[0]
    assert_allclose(forecast["hours"][0]["t_out_c"], expected[1], rtol=1e-12)


def _save_mpc_plan(app: FastAPI, building_id: str, hour: int, powers: list[float]) -> None:
    """Stand-in for the hourly cycle: store an MPC plan with the given hourly HP powers."""
    with app.state.sessionmaker() as s:
        save_plan(
            s, building_id=building_id, hour_ts=hour, source="mpc", setpoint_c=20.0,
            p_hp_kw=powers[0], p_bh_kw=0.25,
            steps=[PlanStep(hour + i * HOUR_S, p, 0.25, 20.0) for i, p in enumerate(powers)],
            reason="test plan", generated_ts=hour, param_version=None,
        )  # fmt: skip
        s.commit()


def test_gateway_applies_plans_holds_them_then_falls_back(
    app: FastAPI, api: httpx.Client, house: House, weather: WeatherYear
) -> None:
    create_demo_building(app.state.sessionmaker, house, building_id="b2")
    keys = create_demo_keys(app.state.sessionmaker, "b2")
    sim = _house_at(house, weather, 15)
    gateway = VirtualGateway(api, sim, key=keys.gateway, building_id="b2")
    h0 = sim.start_ts
    _save_mpc_plan(app, "b2", h0, [1.5, 0.7, 2.9])
    gateway.run_until(h0 + 3 * HOUR_S)
    modes = [gateway.stats.steps[m] for m in ("mpc", "held", "fallback")]
    assert modes == [12, 12, 12]  # the plan, its next hour held, then the thermostat
    assert_allclose(sim.record.p_hp_kw[:24], [1.5] * 12 + [0.7] * 12)
    assert_allclose(sim.record.p_bh_kw[:24], [0.25] * 24)
    assert gateway.stats.hour_source == {h0: "mpc", h0 + HOUR_S: "fallback", h0 + 7200: "fallback"}
    assert gateway.stats.fallback_hour_share(since_ts=h0 + HOUR_S) == 1.0
    # A plan stored during an hour is picked up at the next 5-minute step (ETag changes).
    _save_mpc_plan(app, "b2", h0 + 3 * HOUR_S, [0.0])
    no_hold = VirtualGateway(api, sim, key=keys.gateway, building_id="b2", hold_plan=False)
    no_hold.run_until(h0 + 3 * HOUR_S + 600)
    assert no_hold.stats.steps == {"mpc": 2} and sim.record.p_hp_kw[-2:] == [0.0, 0.0]


def test_gateway_errors_name_the_request(
    app: FastAPI, api: httpx.Client, house: House, weather: WeatherYear
) -> None:
    sim = _house_at(house, weather, 15)
    gateway = VirtualGateway(api, sim, key="bldg_nope_nope", building_id="none", retries=0)
    with pytest.raises(GatewayError, match="401"):
        gateway.step()


def test_history_is_posted_through_ingest(
    app: FastAPI, api: httpx.Client, house: House, weather: WeatherYear
) -> None:
    create_demo_building(app.state.sessionmaker, house, building_id="b3")
    keys = create_demo_keys(app.state.sessionmaker, "b3")
    sim = _house_at(house, weather, 15)
    gateway = VirtualGateway(api, sim, key=keys.gateway, building_id="b3")
    thermostat = post_thermostat_history(gateway, sim.start_ts + DAY_S + HOUR_S, batch_steps=100)
    assert gateway.stats.accepted == 300 and gateway.stats.requests == 3
    assert thermostat.integral_kw.shape == (1,)
    # Re-posting is idempotent (duplicates, nothing stored twice).
    rows = [sim.step(0.0, 0.0) for _ in range(2)]
    gateway.post_samples(rows + rows)
    assert gateway.stats.accepted == 302 and gateway.stats.duplicates == 2
