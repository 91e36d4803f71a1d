"""The closed loop through the HTTP API: a simulated house behind the virtual gateway posts
telemetry and forecasts, the hourly cycle runs via ``POST …/cycle``, the house applies
``/action``. Also the gateway's pieces: the chunked house against the closed-loop runner,
the fallback thermostat, held plans, and the in-process transport."""

from __future__ import annotations

import dataclasses
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from numpy.testing import assert_allclose

from controller.kpis import CostWeights, compute_kpis
from controller.sim.closed_loop import run_closed_loop
from controller.sim.house import House, load_house
from controller.sim.thermostat import ThermostatController
from controller.sim.weather import WeatherYear, load_weather
from service.api.app import create_app
from service.core.clock import ManualClock
from service.core.settings import ActionSettings, CycleSettings, Settings
from service.core.timeutil import iso
from service.demo.counterfactual import Twin
from service.demo.gateway_loop import GatewayError, VirtualGateway
from service.demo.house import HOUR_S, SimulatedHouse, day_start_ts
from service.demo.replay import run_cycle_request, run_hourly_loop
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


def _house_at(house: House, weather: WeatherYear, day: int, **kw: Any) -> SimulatedHouse:
    return SimulatedHouse(house, weather, day_start_ts(weather, day), **kw)


def test_chunked_house_matches_the_closed_loop_runner(house: House, weather: WeatherYear) -> None:
    # Greensboro's TMY3 is in UTC−5: 00:00 local on 11 January is 05:00 UTC.
    assert iso(day_start_ts(weather, 11)) == "2023-01-11T05:00:00Z"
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
    # The gateway's own holding is what is tested: the server must not carry plans over.
    app.state.settings = app.state.settings.model_copy(
        update={"action": ActionSettings(carry_over_h=0)}
    )
    create_demo_building(app.state.sessionmaker, house, building_id="b2")
    keys = create_demo_keys(app.state.sessionmaker, "b2")
    sim = _house_at(house, weather, 15)
    h0 = sim.start_ts
    _save_mpc_plan(app, "b2", h0, [1.5, 0.7, 2.9])
    gateway = VirtualGateway(api, sim, key=keys.gateway, building_id="b2", hold_plan_h=1)
    gateway.run_until(h0 + 3 * HOUR_S)
    modes = [gateway.stats.steps[m] for m in ("mpc", "held", "fallback")]
    assert modes == [12, 12, 12]  # the plan, its next hour held, then the thermostat
    assert_allclose(sim.record.p_hp_kw[:24], [1.5] * 12 + [0.7] * 12)
    assert_allclose(sim.record.p_bh_kw[:24], [0.25] * 24)
    assert gateway.stats.hour_source == {h0: "mpc", h0 + HOUR_S: "fallback", h0 + 7200: "fallback"}
    assert gateway.stats.fallback_hour_share(since_ts=h0 + HOUR_S) == 1.0
    # A plan stored during an hour is picked up at the next 5-minute step (ETag changes).
    gateway.run_until(h0 + 3 * HOUR_S + 600)
    _save_mpc_plan(app, "b2", h0 + 3 * HOUR_S, [0.0])
    gateway.run_until(h0 + 3 * HOUR_S + 1200)
    assert gateway.stats.steps["mpc"] == 14 and sim.record.p_hp_kw[-2:] == [0.0, 0.0]
    # Holding for longer follows the held plan into its third hour.
    longer = _house_at(house, weather, 15)
    patient = VirtualGateway(api, longer, key=keys.gateway, building_id="b2", hold_plan_h=2)
    patient.run_until(h0 + 3 * HOUR_S)
    assert patient.stats.steps == {"mpc": 12, "held": 24}
    assert_allclose(longer.record.p_hp_kw[24:], [2.9] * 12)
    with pytest.raises(ValueError, match="hold_plan_h"):
        VirtualGateway(api, longer, key=keys.gateway, hold_plan_h=-1)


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


# Small learning budgets: the loop through the API is under test, not the model quality
# (bench/closed_loop.py measures that with the defaults).
FAST_CYCLE: dict[str, Any] = {
    "sysid_iter": 8,
    "sysid_starts": 1,
    "imitation_epochs": 3,
    "calibration_iter": 10,
    "calibration_windows": 2,
    "online_steps": 2,
}


@pytest.mark.slow
def test_closed_loop_through_the_api(
    tmp_path: Path, house: House, weather: WeatherYear, sqlite_template: Path
) -> None:
    """4 days of thermostat history, then 36 hours in closed loop: every hour's cycle
    plans with the MPC (the first one fits the model), the house applies each plan, the
    daemon learns hour by hour, and a higher discomfort price changes the plan."""
    db = tmp_path / "loop.db"
    shutil.copyfile(sqlite_template, db)
    settings = Settings(database_url=f"sqlite:///{db}", cycle=CycleSettings(**FAST_CYCLE))
    sim = _house_at(house, weather, 15)
    loop_start = sim.start_ts + 4 * DAY_S
    clock = ManualClock(loop_start)
    app = create_app(settings, clock=clock)
    factory = app.state.sessionmaker
    create_demo_building(factory, house, building_id="loop")
    keys = create_demo_keys(factory, "loop")
    op = {"Authorization": f"Bearer {keys.operator}"}
    with in_process_client(app) as api:
        gateway = VirtualGateway(
            api, sim, key=keys.gateway, building_id="loop", post_every_steps=12
        )
        thermostat = post_thermostat_history(gateway, loop_start)
        loop_step = sim.record.n_steps
        twin = Twin(sim.fork(), thermostat)
        records = run_hourly_loop(
            gateway, clock, building_id="loop", operator_key=keys.operator,
            until_ts=loop_start + 36 * HOUR_S,
        )  # fmt: skip
        assert [r.source for r in records] == ["mpc"] * 36, [r.reason for r in records]
        assert gateway.stats.steps == {"mpc": 36 * 12}
        assert gateway.stats.rejected == 0 and gateway.stats.accepted == 4 * 288 + 36 * 12
        # The house applied exactly what /action said, hour by hour.
        for i in (0, 17, 35):
            hour = loop_start + i * HOUR_S
            action = api.get(
                "/v1/buildings/loop/action", params={"at": iso(hour)}, headers=op
            ).json()
            applied = sim.record.p_hp_kw[loop_step + 12 * i : loop_step + 12 * (i + 1)]
            assert action["source"] == "mpc" and action["valid_from"] == iso(hour)
            assert_allclose(applied, [action["p_hp_kw"]] * 12, rtol=0, atol=1e-12)
        # It learned online: the watermark follows the hours, parameter versions grow.
        building = api.get("/v1/buildings/loop", headers=op).json()
        assert building["learned_until"] == iso(loop_start + 34 * HOUR_S)
        params = api.get("/v1/buildings/loop/params", headers=op)
        assert params.status_code == 200, params.text
        # The MPC pre-heats instead of calling the backup heater at the morning set-up.
        twin.run_until(sim.now_ts)
        weights = CostWeights()
        ours, theirs = sim.kpis(weights, start=loop_step), twin.kpis(weights)
        assert ours.daily_peak_sum_kw < theirs.daily_peak_sum_kw
        assert ours.backup_kwh < theirs.backup_kwh
        # A higher discomfort price, set by the homeowner, changes the plan of the hour.
        hour = sim.now_ts
        clock.set(hour)
        gateway.prepare_hour()
        before = run_cycle_request(gateway, "loop", hour, keys.operator)
        plan_before = api.get("/v1/buildings/loop/action", params={"at": iso(hour)}, headers=op)
        owner = {"Authorization": f"Bearer {keys.homeowner}"}
        put = api.put(
            "/v1/buildings/loop/discomfort-price", json={"w_c_usd_per_degc_h": 5.0}, headers=owner
        )
        assert put.status_code == 200, put.text
        after = run_cycle_request(gateway, "loop", hour, keys.operator)
        plan_after = api.get("/v1/buildings/loop/action", params={"at": iso(hour)}, headers=op)
        assert before.source == after.source == "mpc"
        energy = [
            sum(s["p_hp_kw"] + s["p_bh_kw"] for s in p.json()["plan"])
            for p in (plan_before, plan_after)
        ]
        assert energy[1] > energy[0], energy
    app.state.engine.dispose()
