"""The LP oracle: consistent with the simulator and KPIs, optimal, and never worse."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controller.closed_loop import Environment, run_closed_loop
from controller.house import House, house_from_dict, load_house
from controller.kpis import CostWeights, compute_kpis, kpis_from_series
from controller.oracle import OracleController
from controller.schedule import ComfortSchedule
from controller.simulator import HouseSimulator, TrueHouse
from controller.thermostat import ThermostatController
from controller.weather import WeatherYear, load_weather


def _house(c_m: float | None, **state: float) -> House:
    theta = {"C": 2.0, "R_m": 1.0, "R_out": 5.0, "T_m": 19.0, "eta": 0.97, "alpha": 5.0}
    theta.update(state)
    raw: dict[str, Any] = {
        "theta_state": theta,
        "p_hp_max_kw": 2.5,
        "p_bh_max_kw": 4.0,
        "simulator": {"sensor_noise_std_c": 0.05, "internal_gains_kw": 0.25, "C_m": c_m},
    }
    return house_from_dict(raw)


def _cold_weather() -> WeatherYear:
    hours = np.arange(8760.0)
    t_out = -4.0 + 6.0 * np.sin(2 * np.pi * (hours - 9.0) / 24.0)
    ghi = np.clip(450.0 * np.sin(2 * np.pi * (hours - 6.0) / 24.0), 0.0, None)
    return WeatherYear("cold", t_out, ghi)


def _open_loop_cost(
    house: House, env: Environment, weights: CostWeights, u_kw: np.ndarray, t0_h: float
) -> float:
    """Eq. 7 cost (KPIs) of applying hourly powers ``u_kw`` (H, 2) open loop from ``t0_h``."""
    truth = TrueHouse.from_houses([house])
    n = 12 * u_kw.shape[0]
    sim = HouseSimulator(truth, env.weather, t0_h, n, env.schedule.at_hours([t0_h])[0])
    for k in range(n):
        sim.step(u_kw[k // 12, 0], u_kw[k // 12, 1])
    k = kpis_from_series(
        sim.t_h,
        sim.z[0, :, 0],
        env.schedule.at_hours(sim.t_h),
        sim.u_kw[0, :, 0],
        sim.u_kw[0, :, 1],
        sim.dt_h,
        weights,
    )
    return k.cost_usd


@pytest.mark.parametrize("c_m", [None, 10.0])
def test_the_lp_objective_is_the_kpi_cost_of_its_plan(c_m: float | None) -> None:
    house = _house(c_m)
    env = Environment(_cold_weather(), ComfortSchedule.day_night())
    truth = TrueHouse.from_houses([house])
    weights = CostWeights(0.15, 0.3, 0.8)
    oracle = OracleController(truth, env, weights)
    t0_h = 24.0 * 40  # midnight: the 24 h horizon is exactly one calendar day
    plan = oracle.plan(t0_h, truth.initial_state(np.array([18.0])), np.zeros(1))[0]
    assert plan.u_kw.shape == (24, 2)
    assert_allclose(_open_loop_cost(house, env, weights, plan.u_kw, t0_h), plan.objective_usd)


def test_the_plan_beats_perturbed_plans() -> None:
    house = _house(10.0)
    env = Environment(_cold_weather(), ComfortSchedule.day_night())
    truth = TrueHouse.from_houses([house])
    weights = CostWeights(0.15, 0.2, 0.8)
    t0_h = 24.0 * 40
    plan = OracleController(truth, env, weights).plan(
        t0_h, truth.initial_state(np.array([18.0])), np.zeros(1)
    )[0]
    best = _open_loop_cost(house, env, weights, plan.u_kw, t0_h)
    rng = np.random.default_rng(0)
    for _ in range(5):
        u = np.clip(plan.u_kw + rng.normal(0.0, 0.3, plan.u_kw.shape), 0.0, [2.5, 4.0])
        assert _open_loop_cost(house, env, weights, u, t0_h) >= best - 1e-9


def test_time_of_use_prices_move_energy_out_of_expensive_hours() -> None:
    house = _house(None)
    env = Environment(_cold_weather(), ComfortSchedule.day_night())
    truth = TrueHouse.from_houses([house])
    tariff = tuple(0.45 if 16 <= h < 20 else 0.1 for h in range(24))
    flat, tou = CostWeights(0.15), CostWeights(tariff)
    z0, t0_h = truth.initial_state(np.array([18.0])), 24.0 * 40
    u_flat = OracleController(truth, env, flat).plan(t0_h, z0, np.zeros(1))[0].u_kw
    u_tou = OracleController(truth, env, tou).plan(t0_h, z0, np.zeros(1))[0].u_kw
    expensive = slice(16, 20)
    assert u_tou[expensive].sum() < u_flat[expensive].sum() - 0.5
    assert _open_loop_cost(house, env, tou, u_tou, t0_h) <= _open_loop_cost(
        house, env, tou, u_flat, t0_h
    )


def test_a_batch_is_planned_like_its_houses() -> None:
    houses = [_house(8.0), _house(8.0, C=3.5, R_out=3.0)]
    env = Environment(_cold_weather(), ComfortSchedule.day_night())
    weights = CostWeights()
    truth = TrueHouse.from_houses(houses)
    z0 = truth.initial_state(np.array([18.0, 19.0]))
    batch = OracleController(truth, env, weights, horizon_h=6).plan(100.0, z0, np.array([0, 1.0]))
    for b, house in enumerate(houses):
        one = TrueHouse.from_houses([house])
        single = OracleController(one, env, weights, horizon_h=6).plan(
            100.0, z0[b : b + 1], np.array([float(b)])
        )[0]
        assert_allclose(batch[b].objective_usd, single.objective_usd, rtol=1e-7)


@pytest.mark.parametrize(
    ("house", "weather", "start_day"),
    [
        (load_house(), load_weather("greensboro"), 15),
        (_house(12.0), _cold_weather(), 60),
    ],
    ids=["example-greensboro", "synthetic"],
)
def test_the_oracle_is_never_worse_than_the_thermostat(
    house: House, weather: WeatherYear, start_day: int
) -> None:
    truth = TrueHouse.from_houses([house])
    env = Environment(weather, house.schedule)
    weights = CostWeights()
    runs = {
        c.name: run_closed_loop(truth, env, c, start_day, 2, warmup_h=6.0)
        for c in (ThermostatController(truth.u_max_kw), OracleController(truth, env, weights))
    }
    cost = {name: compute_kpis(r, weights).cost_usd for name, r in runs.items()}
    assert cost["oracle"] <= cost["thermostat"]
    # It plans within the limits, so the simulator never has to clip it.
    assert runs["oracle"].p_hp_kw.max() <= house.p_hp_max_kw + 1e-9
    assert runs["oracle"].p_bh_kw.max() <= house.p_bh_max_kw + 1e-9


def test_noise_does_not_reach_the_oracle() -> None:
    quiet = _house(10.0)
    noisy = dataclasses.replace(
        quiet, simulator=dataclasses.replace(quiet.simulator, sensor_noise_std_c=1.0)
    )
    env = Environment(_cold_weather(), ComfortSchedule.day_night())
    weights = CostWeights()
    results = []
    for house in (quiet, noisy):
        truth = TrueHouse.from_houses([house])
        results.append(run_closed_loop(truth, env, OracleController(truth, env, weights), 50, 0.25))
    assert_allclose(results[0].t_in_c, results[1].t_in_c)
