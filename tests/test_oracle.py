"""The LP oracle: consistent with the simulator and KPIs, optimal, and never worse."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.optimize import linprog

from controller.kpis import CostWeights, compute_kpis, cumulative_cost, kpis_from_series
from controller.model.schedule import ComfortSchedule
from controller.sim.closed_loop import Environment, run_closed_loop
from controller.sim.controllers import build_controller
from controller.sim.house import House, house_from_dict, load_house
from controller.sim.oracle import OracleController, away_at
from controller.sim.overrides import Equipment, Override, OverrideSchedule, home_feature_effects
from controller.sim.simulator import HouseSimulator, TrueHouse
from controller.sim.thermostat import ThermostatController
from controller.sim.weather import WeatherYear, load_weather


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
    house: House,
    env: Environment,
    weights: CostWeights,
    u_kw: np.ndarray,
    t0_h: float,
    x0_c: float | None = None,
) -> float:
    """Eq. 7 cost (KPIs) of applying hourly powers ``u_kw`` (H, 2) open loop from ``t0_h``."""
    truth = TrueHouse.from_houses([house])
    n = 12 * u_kw.shape[0]
    sim = HouseSimulator(truth, env.weather, t0_h, n, x0_c or env.schedule.at_hours([t0_h])[0])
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
        below_only=away_at(env.schedule, sim.t_h),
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


# --- away periods: one-sided discomfort -------------------------------------------------


def _away_env(period: Override) -> Environment:
    schedule = ComfortSchedule.day_night()
    return Environment(_cold_weather(), OverrideSchedule.wrap(schedule, (), (period,)))


def _reference_lp(
    house: House, env: Environment, weights: CostWeights, t0_h: float, hours: int, x0_c: float
) -> tuple[float, np.ndarray]:
    """Independent reference: the oracle's problem as a dense LP over (u, e, p), with the
    indoor temperature affine in u from impulse responses of the simulator itself, and the
    discomfort rows written per step from the KPIs' rule (one row on away steps)."""
    truth = TrueHouse.from_houses([house])
    n = 12 * hours

    def roll(u_kw: np.ndarray) -> np.ndarray:
        sim = HouseSimulator(truth, env.weather, t0_h, n, x0_c)
        for k in range(n):
            sim.step(u_kw[k // 12, 0], u_kw[k // 12, 1])
        return sim.z[0, 1:, 0]

    free = roll(np.zeros((hours, 2)))
    phi = np.zeros((n, 2 * hours))  # ∂T_{j+1}/∂u, columns: hp hours, then backup hours
    for col in range(2 * hours):
        u = np.zeros((hours, 2))
        u[col % hours, col // hours] = 1.0
        phi[:, col] = roll(u) - free
    ends = t0_h + (np.arange(n) + 1) / 12.0
    target = env.schedule.at_hours(ends)
    away = env.schedule.away_at_hours(ends)
    nu = 2 * hours
    n_var = nu + n + 1  # u, e_j, one day's peak (the horizon lies in one calendar day)
    rows, rhs = [], []
    for j in range(n):
        e = np.zeros(n_var)
        e[nu + j] = -1.0
        rows.append(np.concatenate([-phi[j], e[nu:]]))  # target − T_j ≤ e_j
        rhs.append(free[j] - target[j])
        if not away[j]:
            rows.append(np.concatenate([phi[j], e[nu:]]))  # T_j − target ≤ e_j
            rhs.append(target[j] - free[j])
    for k in range(hours):
        row = np.zeros(n_var)
        row[[k, hours + k]] = 1.0
        row[-1] = -1.0
        rows.append(row)
        rhs.append(0.0)
    price = weights.energy_price(t0_h + np.arange(hours))
    cost = np.concatenate([price, price, np.full(n, weights.w_c / 12.0), [weights.w_d]])
    bounds = [(0.0, house.p_hp_max_kw)] * hours + [(0.0, house.p_bh_max_kw)] * hours
    bounds += [(0.0, None)] * (n + 1)
    res = linprog(cost, A_ub=np.array(rows), b_ub=np.array(rhs), bounds=bounds, method="highs")
    assert res.status == 0, res.message
    return float(res.fun), res.x[:nu].reshape(2, hours).T


@pytest.mark.parametrize("c_m", [None, 10.0])
def test_away_steps_are_one_sided_like_an_independent_dense_lp(c_m: float | None) -> None:
    house = _house(c_m)
    t0_h = 24.0 * 40  # midnight; away 01:00–05:00 at 15 °C, then 18 °C night, 21 °C at 06:00
    env = _away_env(Override(t0_h + 1.0, t0_h + 5.0, 15.0))
    truth = TrueHouse.from_houses([house])
    weights = CostWeights(0.15, 0.5, 0.8)
    oracle = OracleController(truth, env, weights, horizon_h=8)
    plan = oracle.plan(t0_h, truth.initial_state(np.array([21.0])), np.zeros(1))[0]
    ref_usd, ref_u = _reference_lp(house, env, weights, t0_h, 8, 21.0)
    assert_allclose(plan.objective_usd, ref_usd, rtol=1e-6)
    assert_allclose(_open_loop_cost(house, env, weights, plan.u_kw, t0_h, 21.0), ref_usd, rtol=1e-6)
    # The same period as a hold (tracked both ways) charges the warm start: costs more.
    hold = OverrideSchedule.wrap(ComfortSchedule.day_night(), (Override(t0_h + 1, t0_h + 5, 15),))
    sym = OracleController(truth, Environment(env.weather, hold), weights, horizon_h=8).plan(
        t0_h, truth.initial_state(np.array([21.0])), np.zeros(1)
    )[0]
    assert plan.objective_usd < sym.objective_usd - 0.05
    # LP solutions may differ where the optimum is not unique; the costs agree above, and
    # the reference's plan costs the same in the simulator.
    assert_allclose(_open_loop_cost(house, env, weights, ref_u, t0_h, 21.0), ref_usd, rtol=1e-6)


def test_away_kpis_are_one_sided_and_match_the_running_cost() -> None:
    house = _house(10.0)
    t0_h = 24.0 * 40
    env = _away_env(Override(t0_h + 2.0, t0_h + 10.0, 15.0))
    truth = TrueHouse.from_houses([house])
    weights = CostWeights(0.15, 1.0, 0.8)
    result = run_closed_loop(truth, env, OracleController(truth, env, weights), 41, 0.5)
    assert result.away is not None
    assert_allclose(result.away, env.schedule.away_at_hours(result.t_h))
    k = compute_kpis(result, weights)
    t, target = result.t_in_c[0, 1:], result.target_c[1:]
    per_step = np.where(result.away[1:], np.maximum(target - t, 0.0), np.abs(t - target))
    assert_allclose(k.discomfort_degch, per_step.sum() * result.dt_h)
    assert_allclose(cumulative_cost(result, weights)[-1], k.cost_usd)


def test_with_an_away_period_the_oracle_costs_no_more_than_the_mpc() -> None:
    """The example house in Greensboro, 15 °C away 08:00 to 06:00 the next day, w_c = 2:
    both plan one-sidedly; the oracle (true model, perfect forecast) costs no more."""
    house, year, start_day = load_house(), load_weather("greensboro"), 11
    t0_h = 24.0 * (start_day - 1)
    period = Override(t0_h + 8.0, t0_h + 30.0, 15.0)
    env = Environment(year, OverrideSchedule.wrap(house.schedule, (), (period,)))
    truth = TrueHouse.from_houses([house])
    weights = CostWeights(w_c=2.0)
    cost, fx = {}, {}
    for name in ("oracle", "mpc"):
        ctrl = build_controller(name, [house], truth, env, weights)
        result = run_closed_loop(truth, env, ctrl, start_day, 1.5)
        cost[name] = compute_kpis(result, weights).cost_usd
        fx[name] = home_feature_effects(result, Equipment(), house.schedule, (), (period,))
    assert cost["oracle"] <= cost["mpc"] + 1e-9
    # Being away lowers the oracle's cost (it may now store heat above the away target,
    # e.g. under the sunk part of a day's peak), and it is back at comfort at the return.
    plain = Environment(year, house.schedule)
    never_away = run_closed_loop(
        truth, plain, OracleController(truth, plain, weights), start_day, 1.5
    )
    assert cost["oracle"] < compute_kpis(never_away, weights).cost_usd
    assert fx["oracle"]["away0_return_c"] >= fx["oracle"]["away0_comfort_c"] - 0.3
