"""Field conditions (controller.sim.field) and the plan-to-setpoint translation."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from controller.kpis import CostWeights, compute_kpis
from controller.setpoint import SetpointConfig, hour_setpoint, round_setpoint
from controller.sim.closed_loop import Environment, Observation, run_closed_loop
from controller.sim.controllers import build_controller
from controller.sim.field import (
    FieldConditions,
    FieldEnvironment,
    ForecastErrors,
    GatewayOutages,
    LostSamples,
    SensorFaults,
)
from controller.sim.house import SHIPPED_HOUSES, House, SimulatorOptions, load_house
from controller.sim.learned import hourly_series
from controller.sim.simulator import TrueHouse
from controller.sim.weather import load_weather

DATA = Path(__file__).parent / "data"
WEIGHTS = CostWeights()


@pytest.fixture(scope="module")
def weather():  # type: ignore[no-untyped-def]
    return load_weather("greensboro")


def one_node_house() -> House:
    """The example house without mass dynamics, gains or noise: the controller's own model."""
    house = load_house()
    return replace(house, simulator=SimulatorOptions())


# --- forecast errors ---------------------------------------------------------------------


def test_forecast_errors_grow_with_lead_and_are_reproducible() -> None:
    errors = ForecastErrors(seed=3)
    draws = np.stack([errors.draw(float(h), 24)[0] for h in range(0, 24 * 400, 7)])
    std = draws.std(axis=0)
    assert std[0] == pytest.approx(0.6, rel=0.15)
    assert std[23] == pytest.approx(2.5, rel=0.15)
    assert np.all(np.diff(errors.t_out_sigma_c(np.arange(1.0, 25.0))) > 0)
    a, b = errors.draw(100.0, 24), errors.draw(100.0, 24)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not np.array_equal(a[0], ForecastErrors(seed=4).draw(100.0, 24)[0])


def test_irradiance_factor_is_daily_lognormal_with_mean_one() -> None:
    errors = ForecastErrors(seed=1)
    _, factor = errors.draw(20.0, 26)  # hours 20..45: days 0, 1 and 2 of the issue
    assert len(set(factor[:4].round(12))) == 1 and len(set(factor[4:28].round(12))) == 1
    assert factor[3] != factor[4]
    logs = np.log([errors.draw(24.0 * d, 1)[1][0] for d in range(3000)])
    assert logs.std() == pytest.approx(0.35, rel=0.1)
    assert np.exp(logs).mean() == pytest.approx(1.0, abs=0.03)


def test_field_environment_forecast_departs_from_the_perfect_one(weather) -> None:  # type: ignore[no-untyped-def]
    house = load_house()
    perfect = Environment(weather, house.schedule).hourly_forecast(240.0, 24)
    field = FieldEnvironment(weather, house.schedule, field=FieldConditions.on(seed=0))
    noisy = field.hourly_forecast(240.0, 24)
    assert not np.allclose(noisy.t_out_c, perfect.t_out_c)
    assert np.array_equal(noisy.x_target_c, perfect.x_target_c)
    assert field.perfect().hourly_forecast(240.0, 24).t_out_c.tolist() == perfect.t_out_c.tolist()


# --- sensor, lost samples, outages in closed loop ------------------------------------------


def test_sensor_noise_rounding_and_lost_rows_in_closed_loop(weather) -> None:  # type: ignore[no-untyped-def]
    house = one_node_house()
    truth = TrueHouse.from_houses([house])
    conditions = FieldConditions(sensor=SensorFaults(seed=5), lost=LostSamples(seed=6))
    env = FieldEnvironment(weather, house.schedule, field=conditions)
    ctrl = build_controller("thermostat", [house], truth, env, WEIGHTS)
    result = run_closed_loop(truth, env, ctrl, 11, 4)
    measured = result.telemetry.t_in_c[0]
    assert np.allclose(measured * 10, np.round(measured * 10), atol=1e-6)
    error = measured - result.t_in_c[0, :-1]
    assert error.std() == pytest.approx(np.sqrt(0.15**2 + 0.1**2 / 12), rel=0.1)
    kept = result.telemetry.kept(0)
    assert 1 - kept.mean() == pytest.approx(0.03, abs=0.012)
    assert len(result.telemetry.frame()) == int(kept.sum())
    t_h = result.t_h[:-1]
    series = hourly_series(t_h, result.telemetry, float(t_h[0]), float(t_h[0]) + 96)
    assert int(series.n_samples.sum()) == int(kept.sum())


def test_outages_are_whole_hours_once_a_week() -> None:
    outages = GatewayOutages(seed=2)
    hours = np.arange(0.0, 168.0 * 6)
    active = np.array([outages.active(h) for h in hours])
    assert int(active.sum()) == 6 * 4
    starts = np.flatnonzero(np.diff(active.astype(int)) == 1) + 1
    for s in starts:
        assert active[s : s + 4].all()


class _Counting:
    """Wraps a controller and records the clock times it was asked to act at."""

    def __init__(self, inner) -> None:  # type: ignore[no-untyped-def]
        self.inner, self.name, self.period_h = inner, inner.name, inner.period_h
        self.calls: list[float] = []

    def act(self, obs: Observation):  # type: ignore[no-untyped-def]
        self.calls.append(obs.t_h)
        return self.inner.act(obs)


def test_during_an_outage_the_gateway_runs_the_fallback_schedule(weather) -> None:  # type: ignore[no-untyped-def]
    house = one_node_house()
    truth = TrueHouse.from_houses([house])
    outages = GatewayOutages(seed=0)
    env = FieldEnvironment(weather, house.schedule, field=FieldConditions(outages=outages))
    ctrl = _Counting(build_controller("mpc", [house], truth, env, WEIGHTS))
    result = run_closed_loop(truth, env, ctrl, 11, 7)
    cut = [h for h in result.t_h[:-1:12] if outages.active(float(h))]
    assert len(cut) == 4 and not set(cut) & set(ctrl.calls)
    assert len(ctrl.calls) == 7 * 24 - 4
    assert result.field_stats.outage_hours_h == [float(h) for h in cut]
    # The local thermostat keeps the house near the schedule meanwhile.
    during = np.isin(np.floor(result.t_h[:-1]), cut)
    gap = result.target_c[:-1][during] - result.t_in_c[0, :-1][during]
    assert np.abs(gap[24:]).mean() < 0.5  # after the first two hours of settling


# --- the setpoint translation --------------------------------------------------------------


def test_round_setpoint() -> None:
    assert round_setpoint(20.68, 0.5, "nearest") == 20.5
    assert round_setpoint(20.76, 0.5, "nearest") == 21.0
    assert round_setpoint(20.01, 0.5, "up") == 20.5
    assert round_setpoint(20.99, 0.5, "down") == 20.5
    assert round_setpoint(21.0, 0.5, "up") == 21.0
    assert round_setpoint(20.683, 0.0, "nearest") == 20.683


def test_hour_setpoint_modes() -> None:
    cfg = SetpointConfig()
    coast = hour_setpoint(21.3, 20.2, 0.0, 0.0, 3.0, 6.0, cfg)
    assert coast.mode == "coast" and coast.setpoint_c == 19.5 and not coast.backup_allowed
    boost = hour_setpoint(18.2, 20.3, 3.0, 0.0, 3.0, 6.0, cfg)
    assert boost.mode == "pre-heat" and boost.setpoint_c == 21.5 and not boost.backup_allowed
    backup = hour_setpoint(18.2, 18.4, 3.0, 3.5, 3.0, 6.0, cfg)
    assert backup.mode == "pre-heat" and backup.setpoint_c == 20.5 and backup.backup_allowed
    trickle = hour_setpoint(20.9, 21.1, 1.5, 0.9, 3.0, 6.0, cfg)
    assert trickle.mode == "track" and trickle.setpoint_c == 21.0 and not trickle.backup_allowed
    assert "21 °C (track)" in trickle.describe()
    naive = hour_setpoint(21.3, 20.2, 0.0, 0.0, 3.0, 6.0, SetpointConfig(end_of_hour_only=True))
    assert naive.setpoint_c == 20.0


def _planned_vs_realised(weather, gateway: str, naive: bool = False):  # type: ignore[no-untyped-def]
    """The MPC on its own exact model: (planned, realised) end-of-hour temperatures and KPIs."""
    house = one_node_house()
    truth = TrueHouse.from_houses([house])
    conditions = FieldConditions(
        gateway=gateway,  # type: ignore[arg-type]
        setpoint=SetpointConfig(end_of_hour_only=naive),
    )
    env = FieldEnvironment(weather, house.schedule, field=conditions)
    ctrl = build_controller("mpc", [house], truth, env, WEIGHTS)
    planned: list[float] = []
    inner = ctrl.act

    def act(obs):  # type: ignore[no-untyped-def]
        out = inner(obs)
        planned.append(float(ctrl.last_hour_plan.x1_c[0]))  # type: ignore[attr-defined]
        return out

    ctrl.act = act  # type: ignore[method-assign]
    result = run_closed_loop(truth, env, ctrl, 11, 3)
    realised = result.t_in_c[0, 12::12]
    return np.array(planned), realised, compute_kpis(result, WEIGHTS), result


def test_setpoint_translation_realises_the_plan_through_a_pi_thermostat(weather) -> None:  # type: ignore[no-untyped-def]
    planned, realised, kpis, result = _planned_vs_realised(weather, "setpoint")
    assert result.field_stats.steps == {"setpoint": 3 * 288}
    modes = {s.mode for s in result.field_stats.setpoints}
    assert {"coast", "track", "pre-heat"} <= modes
    error = np.abs(planned - realised)  # °C at the end of each hour
    assert error.mean() < 0.2 and np.quantile(error, 0.9) < 0.4
    _, _, direct, _ = _planned_vs_realised(weather, "power")
    assert kpis.cost_usd < 1.1 * direct.cost_usd
    # Serving only the planned end-of-hour temperature realises the plan no better and
    # costs more (its backup trickles become whole stages of the staged heater).
    planned_n, realised_n, naive, _ = _planned_vs_realised(weather, "setpoint", naive=True)
    assert naive.cost_usd > kpis.cost_usd
    assert np.abs(planned_n - realised_n).mean() >= error.mean() - 0.01


# --- houses and climates ---------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(SHIPPED_HOUSES))
def test_shipped_houses_load_by_name(name: str) -> None:
    house = load_house(name)
    assert house.simulator.C_m is not None and house.p_bh_max_kw > 0


@pytest.mark.parametrize(
    ("file", "low"), [("stockholm_january.epw", -20.0), ("aurora_january.epw", -25.0)]
)
def test_epw_excerpts_cover_three_january_weeks(file: str, low: float) -> None:
    year = load_weather(str(DATA / file))
    assert year.hours == 21 * 24
    assert low < year.t_out_c.min() < -10.0 and year.t_out_c.mean() < 1.0


def test_forecast_irradiance_never_exceeds_the_solar_constant() -> None:
    q = np.full(24, 1300.0)
    capped = ForecastErrors.irradiance(q, np.full(24, 1.5))
    assert capped.max() == 1361.0
    assert np.allclose(ForecastErrors.irradiance(q, np.full(24, 0.5)), 650.0)
