"""KPIs on series small enough to compute by hand, PPD, and the running cost."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from pythermalcomfort.models import pmv_ppd_ashrae

from controller.kpis import (
    COMFORT_ASSUMPTIONS,
    CostWeights,
    compute_kpis,
    cumulative_cost,
    daily_peaks,
    kpis_from_series,
    ppd_percent,
)
from controller.sim.closed_loop import Environment, run_closed_loop
from controller.sim.house import load_house
from controller.sim.simulator import TrueHouse
from controller.sim.thermostat import ThermostatController
from controller.sim.weather import WeatherYear

# Four half-hour steps from 23:00 on 1 January (clock 23 h) across midnight.
T_H = np.array([23.0, 23.5, 24.0, 24.5, 25.0])
T_IN = np.array([20.0, 21.0, 19.0, 22.0, 20.0])
TARGET = np.array([21.0, 21.0, 21.0, 21.0, 18.0])
P_HP = np.array([1.0, 2.0, 0.0, 1.0])
P_BH = np.array([0.0, 1.0, 0.0, 0.0])


def test_kpis_of_a_tiny_series_match_the_hand_computation() -> None:
    k = kpis_from_series(T_H, T_IN, TARGET, P_HP, P_BH, 0.5, CostWeights(0.15, 0.2, 0.8))
    # Energy: (1 + 3 + 0 + 1) kW × 0.5 h; the heat pump 4 × 0.5, the backup 1 × 0.5.
    assert_allclose([k.energy_kwh, k.hp_kwh, k.backup_kwh], [2.5, 2.0, 0.5])
    # After each step: 21, 19, 22, 20 against 21, 21, 21, 18 → 0 + 2 + 1 + 2 °C, × 0.5 h.
    assert_allclose(k.discomfort_degch, 2.5)
    # Hourly means: 23:00 → (1 + 3)/2 = 2 kW on day 1; 00:00 → (0 + 1)/2 = 0.5 kW on day 2.
    assert_allclose([k.peak_kw, k.daily_peak_sum_kw], [2.0, 2.5])
    assert_allclose(k.energy_cost_usd, 0.15 * 2.5)
    assert_allclose(k.discomfort_cost_usd, 0.2 * 2.5)
    assert_allclose(k.peak_cost_usd, 0.8 * 2.5)
    assert_allclose(k.cost_usd, 0.375 + 0.5 + 2.0)
    assert (k.t_min_c, k.t_max_c) == (19.0, 22.0)
    assert_allclose(k.ppd_mean, ppd_percent(T_IN[1:]).mean())
    assert set(k.to_dict()) >= {"cost_usd", "ppd_max", "daily_peak_sum_kw"}


def test_hourly_energy_prices_apply_by_clock_hour() -> None:
    tariff = [0.1] * 23 + [0.3]  # a daily time-of-use profile: 23:00–24:00 costs 0.3 $/kWh
    k = kpis_from_series(T_H, T_IN, TARGET, P_HP, P_BH, 0.5, CostWeights(tuple(tariff)))
    assert_allclose(k.energy_cost_usd, 0.3 * (1 + 3) * 0.5 + 0.1 * (0 + 1) * 0.5)
    year = CostWeights(tuple(np.arange(8760.0)))  # hour-of-year prices wrap after a year
    assert_allclose(year.energy_price([0.0, 23.9, 8760.0 + 5.0, -1.0]), [0.0, 23.0, 5.0, 8759.0])
    with pytest.raises(ValueError, match="w_c"):
        CostWeights(w_c=-1.0)


def test_daily_peaks_group_hourly_means_by_calendar_day() -> None:
    t_h = np.arange(0.0, 48.0, 0.25)
    p_kw = np.where((t_h >= 5.0) & (t_h < 5.5), 8.0, 1.0)  # 30 minutes at 8 kW on day 1
    assert_allclose(daily_peaks(t_h, p_kw), [4.5, 1.0])


def test_ppd_is_the_vectorised_ashrae_model_under_the_stated_assumptions() -> None:
    t = np.array([16.0, 18.0, 20.0, 21.0, 23.0, 26.0])
    scalar = [
        pmv_ppd_ashrae(
            tdb=float(x),
            tr=float(x),
            vr=0.1,
            rh=50.0,
            met=1.2,
            clo=1.0,
            limit_inputs=False,
            round_output=False,
        ).ppd
        for x in t
    ]
    assert_allclose(ppd_percent(t), np.asarray(scalar, dtype=float).ravel())
    # ISO 7730 / ASHRAE 55: PPD = 100 − 95·exp(−0.03353 PMV⁴ − 0.2179 PMV²) ≥ 5 %.
    result = pmv_ppd_ashrae(
        tdb=t, tr=t, vr=0.1, rh=50, met=1.2, clo=1.0, limit_inputs=False, round_output=False
    )
    pmv = np.asarray(result.pmv, dtype=float)
    expected = 100 - 95 * np.exp(-0.03353 * pmv**4 - 0.2179 * pmv**2)
    assert_allclose(ppd_percent(t), expected, rtol=1e-6)
    assert ppd_percent(t).min() >= 5.0
    assert COMFORT_ASSUMPTIONS["relative_humidity_pct"] == 50.0


def test_closed_loop_kpis_and_running_cost_agree() -> None:
    house = load_house()
    hours = np.arange(8760.0)
    weather = WeatherYear("cold", -2.0 + 5.0 * np.sin(2 * math.pi * hours / 24.0), 0.0 * hours)
    truth = TrueHouse.from_houses([house])
    env = Environment(weather, house.schedule)
    result = run_closed_loop(truth, env, ThermostatController(truth.u_max_kw), 30, 1.5)
    weights = CostWeights(w_e=0.2, w_c=0.5, w_d=1.0)
    k = compute_kpis(result, weights)
    direct = kpis_from_series(
        result.t_h,
        result.t_in_c[0],
        result.target_c,
        result.p_hp_kw[0],
        result.p_bh_kw[0],
        result.dt_h,
        weights,
    )
    assert k == direct
    running = cumulative_cost(result, weights)
    assert running.shape == result.t_h.shape
    assert running[0] == 0.0 and np.all(np.diff(running) >= -1e-12)
    assert_allclose(running[-1], k.cost_usd)
    assert len(daily_peaks(result.t_h[:-1], result.p_hp_kw[0] + result.p_bh_kw[0])) == 2


def test_away_boundaries_charge_only_being_too_cold() -> None:
    # Boundaries 1 and 2 (21 vs 21, 19 vs 21) and 3 (22 vs 21) flagged away: only the
    # 2 °C deficit at boundary 2 counts there; boundary 4 (20 vs 18) stays two-sided.
    away = np.array([False, True, True, True, False])
    k = kpis_from_series(T_H, T_IN, TARGET, P_HP, P_BH, 0.5, CostWeights(), below_only=away)
    assert_allclose(k.discomfort_degch, (0 + 2 + 0 + 2) * 0.5)
    assert_allclose(k.cost_usd, k.energy_cost_usd + 0.2 * 2.0 + k.peak_cost_usd)
    with pytest.raises(ValueError, match="below_only"):
        kpis_from_series(T_H, T_IN, TARGET, P_HP, P_BH, 0.5, CostWeights(), below_only=away[1:])
