"""Ground-truth simulator: exact steps against numerical integration, limits, telemetry."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp

from controller.sim.house import House, house_from_dict
from controller.sim.simulator import SIM_DT_H, TELEMETRY_COLUMNS, HouseSimulator, TrueHouse
from controller.sim.weather import WeatherYear


def _house(c_m: float | None, noise: float = 0.0, seed: int = 0, **state: float) -> House:
    theta = {"C": 2.5, "R_m": 1.2, "R_out": 5.0, "T_m": 19.0, "eta": 0.95, "alpha": 4.0}
    theta.update(state)
    gains = [0.1 + 0.02 * h for h in range(24)]
    raw: dict[str, Any] = {
        "theta_state": theta,
        "p_hp_max_kw": 2.5,
        "p_bh_max_kw": 5.0,
        "cop": {"model": "staffell", "t_sink_c": 40.0},
        "simulator": {"sensor_noise_std_c": noise, "internal_gains_kw": gains, "seed": seed},
    }
    if c_m is not None:
        raw["simulator"]["C_m"] = c_m
    return house_from_dict(raw)


def _weather() -> WeatherYear:
    hours = np.arange(8760.0)
    t_out = 3.0 + 6.0 * np.sin(2 * np.pi * hours / 24.0) + 2.0 * np.cos(2 * np.pi * hours / 97.0)
    ghi = np.clip(600.0 * np.sin(2 * np.pi * (hours - 6.0) / 24.0), 0.0, None)
    return WeatherYear("synthetic", t_out, ghi)


def _staffell(t_out_c: float, t_sink_c: float = 40.0) -> float:
    delta = min(max(t_sink_c - t_out_c, 15.0), 60.0)
    return 6.81 - 0.121 * delta + 0.000630 * delta**2


def _integrate(house: House, sim: HouseSimulator, z0: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Integrate the house's ODE step by step with solve_ivp, inputs held over each step."""
    th = house.theta_state
    c_m = house.simulator.C_m
    z, out = np.array(z0, dtype=float), [np.array(z0, dtype=float)]
    for k in range(u.shape[0]):
        t_out, q_sol, q_int = sim.t_out_c[k], sim.q_sol_wm2[k], sim.q_int_kw[0, k]
        heat = _staffell(t_out) * u[k, 0] + th["eta"] * u[k, 1] + th["alpha"] * q_sol / 1000 + q_int

        def rhs(_t: float, y: np.ndarray, t_out: float = t_out, heat: float = heat) -> list[float]:
            t_mass = th["T_m"] if c_m is None else y[1]
            d_air = ((t_mass - y[0]) / th["R_m"] + (t_out - y[0]) / th["R_out"] + heat) / th["C"]
            return [d_air] if c_m is None else [d_air, (y[0] - y[1]) / th["R_m"] / c_m]

        z = solve_ivp(rhs, (0.0, SIM_DT_H), z, method="DOP853", rtol=1e-11, atol=1e-11).y[:, -1]
        out.append(z)
    return np.stack(out)


@pytest.mark.parametrize("c_m", [None, 12.0])
def test_exact_steps_match_numerical_integration(c_m: float | None) -> None:
    house = _house(c_m)
    truth = TrueHouse.from_houses([house])
    n = 72
    sim = HouseSimulator(truth, _weather(), t0_h=30.0, n_steps=n, t_in0_c=17.0)
    rng = np.random.default_rng(3)
    u = rng.uniform(0.0, 1.0, (n, 2)) * np.array([2.5, 5.0])
    for k in range(n):
        sim.step(u[k, 0], u[k, 1])
    reference = _integrate(house, sim, sim.z[0, 0], u)
    assert truth.n_states == (1 if c_m is None else 2)
    assert_allclose(sim.z[0], reference, rtol=0, atol=1e-8)


def test_a_huge_thermal_mass_is_the_constant_t_m_model() -> None:
    weather = _weather()
    one = HouseSimulator(TrueHouse.from_houses([_house(None)]), weather, 10.0, 48, 20.0)
    two = HouseSimulator(TrueHouse.from_houses([_house(1e12)]), weather, 10.0, 48, 20.0)
    for sim in (one, two):
        for k in range(48):
            sim.step(1.0 + 0.02 * k, 0.5)
    assert_allclose(two.z[0, :, 0], one.z[0, :, 0], atol=1e-9)
    assert_allclose(two.z[0, :, 1], 19.0, atol=1e-9)


def test_a_batch_steps_like_its_houses_one_by_one() -> None:
    houses = [_house(None), _house(None, C=4.0, R_out=3.0, alpha=1.0)]
    weather = _weather()
    batch = HouseSimulator(TrueHouse.from_houses(houses), weather, 100.0, 24, np.array([18, 21]))
    singles = [
        HouseSimulator(TrueHouse.from_houses([h]), weather, 100.0, 24, x0)
        for h, x0 in zip(houses, (18.0, 21.0), strict=True)
    ]
    for k in range(24):
        u_hp, u_bh = np.array([0.3, 2.0]) * (k % 3), np.array([1.0, 0.0])
        batch.step(u_hp, u_bh)
        for b, sim in enumerate(singles):
            sim.step(u_hp[b], u_bh[b])
    for b, sim in enumerate(singles):
        assert_allclose(batch.z[b], sim.z[0], atol=1e-12)


def test_powers_are_clipped_to_the_house_limits() -> None:
    sim = HouseSimulator(TrueHouse.from_houses([_house(None)]), _weather(), 0.0, 3, 20.0)
    assert_allclose(sim.step(10.0, -1.0), [[2.5, 0.0]])
    assert_allclose(sim.step(-3.0, 99.0), [[0.0, 5.0]])
    assert_allclose(sim.step(np.nan, 1.5), [[0.0, 1.5]])
    telemetry = sim.telemetry()
    assert_allclose(telemetry.p_hp_kw, [[2.5, 0.0, 0.0]])
    assert_allclose(telemetry.p_bh_kw, [[0.0, 5.0, 1.5]])


def test_telemetry_rows_are_what_a_gateway_posts() -> None:
    house = _house(8.0, noise=0.2, seed=7)
    n = 2000
    sim = HouseSimulator(TrueHouse.from_houses([house]), _weather(), 48.0, n, 20.0)
    measured = []
    for _ in range(n):
        measured.append(sim.measured_t_in_c()[0])
        sim.step(1.0, 0.0)
    telemetry = sim.telemetry()
    frame = telemetry.frame()
    assert tuple(frame.columns) == TELEMETRY_COLUMNS
    assert len(frame) == n
    assert_allclose(frame["t_in_c"], measured)  # the rows report what the controller saw
    error = frame["t_in_c"].to_numpy() - sim.z[0, :n, 0]
    assert abs(error.mean()) < 0.03 and 0.18 < error.std() < 0.22
    assert_allclose(frame["t_out_c"], sim.t_out_c)
    stamps = pd.to_datetime([r["ts"] for r in telemetry.rows()])
    assert (np.diff(stamps) == pd.Timedelta(minutes=5)).all()
    assert stamps[0].isoformat() == "2023-01-03T00:00:00+00:00"
    # The same seed reproduces the same noise; another seed does not.
    again = HouseSimulator(TrueHouse.from_houses([house]), _weather(), 48.0, 5, 20.0)
    other = dataclasses.replace(house, simulator=dataclasses.replace(house.simulator, seed=8))
    third = HouseSimulator(TrueHouse.from_houses([other]), _weather(), 48.0, 5, 20.0)
    assert again.measured_t_in_c()[0] == measured[0] != third.measured_t_in_c()[0]
