"""Home features in the simulator: power cap, lockouts, minimum modulation, hold, away."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose
from typer.testing import CliRunner

from controller.kpis import CostWeights, compute_kpis
from controller.model.schedule import ComfortSchedule
from controller.sim.closed_loop import ClosedLoopResult, Environment, run_closed_loop
from controller.sim.controllers import build_controller, default_cost_params
from controller.sim.house import load_house
from controller.sim.overrides import (
    Equipment,
    Override,
    OverrideSchedule,
    effective_target,
    home_feature_effects,
    override_source,
)
from controller.sim.simulator import TrueHouse
from controller.sim.weather import load_weather
from service.cli.main import _register, app

HOUSE = load_house(None)
YEAR = load_weather("greensboro")
START_DAY = 11
T0_H = 24.0 * (START_DAY - 1)


def _day_t_out_quantile(q: float) -> float:
    """A quantile of the first day's hourly outdoor temperatures (so lockouts bite)."""
    t = T0_H + np.arange(24.0 * 12) / 12.0
    return float(np.quantile(YEAR.t_out_at(t).reshape(24, 12).mean(axis=1), q))


def _run(
    name: str,
    days: float,
    equipment: Equipment | None = None,
    holds: tuple[Override, ...] = (),
    away: tuple[Override, ...] = (),
    weights: CostWeights | None = None,
) -> ClosedLoopResult:
    weights = weights or CostWeights()
    # One price-derived θ_cost, as every run here compares home features, not calibrations
    # (without a θ_cost the simulator calibrates one per run: tests/test_sim_calibration.py).
    house = replace(HOUSE, theta_cost=default_cost_params(HOUSE, weights).to_dicts()[0])
    schedule = OverrideSchedule.wrap(house.schedule, holds, away)
    env = Environment(YEAR, schedule)
    truth = TrueHouse.from_houses([house])
    ctrl = build_controller(name, [house], truth, env, weights, equipment)
    return run_closed_loop(truth, env, ctrl, START_DAY, days)


def test_effective_target_follows_the_services_rule() -> None:
    schedule = ComfortSchedule.day_night(21.0, 18.0)
    holds = (Override(10.0, 12.0, 23.0),)
    away = (Override(8.0, 30.0, 15.0),)
    t = np.array([5.0, 8.0, 9.5, 10.0, 11.99, 12.0, 29.9, 30.0, 31.0])
    expected = [18.0, 15.0, 15.0, 23.0, 23.0, 15.0, 15.0, 21.0, 21.0]
    assert_allclose(effective_target(t, schedule.at_hours(t), holds, away), expected)
    wrapped = OverrideSchedule.wrap(schedule, holds, away)
    assert_allclose(wrapped.at_hours(t), expected)
    assert_allclose(wrapped.schedule_at_hours(t), schedule.at_hours(t))
    assert list(override_source(t, holds, away)[:5]) == [
        "schedule",
        "away",
        "away",
        "hold",
        "hold",
    ]


@pytest.mark.parametrize("name", ["mpc", "oracle"])
def test_cap_and_backup_lockout_are_honoured(name: str) -> None:
    equipment = Equipment(power_cap_kw=4.0, bh_lockout_above_c=_day_t_out_quantile(0.5))
    result = _run(name, 1.0, equipment)
    fx = home_feature_effects(result, equipment, HOUSE.schedule)
    total = result.p_hp_kw[0] + result.p_bh_kw[0]
    assert total.max() <= 4.0 + 1e-6
    assert fx["max_power_kw"] == pytest.approx(total.max())
    assert fx["bh_lockout_hours"] > 0  # the day has hours above the balance point
    assert fx["backup_kwh_in_lockout"] == pytest.approx(0.0, abs=1e-6)


def test_mpc_honours_hp_lockout_and_minimum_modulation() -> None:
    equipment = Equipment(hp_lockout_below_c=_day_t_out_quantile(0.25), hp_min_kw=1.0)
    result = _run("mpc", 1.0, equipment)
    fx = home_feature_effects(result, equipment, HOUSE.schedule)
    assert fx["hp_lockout_hours"] > 0
    assert fx["hp_kwh_in_lockout"] == pytest.approx(0.0, abs=1e-6)
    assert fx["hp_below_min_hours"] == 0


def test_away_pre_heats_and_hold_is_tracked() -> None:
    weights = CostWeights(w_c=2.0)
    away = (Override(T0_H + 12.0, T0_H + 36.0, 18.0),)
    holds = (Override(T0_H + 40.0, T0_H + 44.0, 23.0),)
    plain = _run("mpc", 2.0, weights=weights)
    home = _run("mpc", 2.0, holds=holds, away=away, weights=weights)
    fx = home_feature_effects(home, Equipment(), HOUSE.schedule, holds, away)
    base = home_feature_effects(plain, Equipment(), HOUSE.schedule, (), away)
    assert fx["away0_mean_c"] < base["away0_mean_c"] - 1.0
    assert abs(fx["away0_return_c"] - fx["away0_comfort_c"]) <= 0.7
    assert fx["away0_comfort_c"] == HOUSE.schedule.at_hours([T0_H + 36.0])[0]
    assert abs(fx["hold0_mean_c"] - 23.0) <= 0.5
    # The KPIs score against the effective target (hold and away applied).
    assert_allclose(
        home.target_c, OverrideSchedule.wrap(HOUSE.schedule, holds, away).at_hours(home.t_h)
    )
    assert compute_kpis(home, weights).discomfort_degch >= 0.0


@pytest.fixture(scope="module")
def runner() -> CliRunner:
    _register()
    return CliRunner()


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["--power-cap-kw", "0"], "--power-cap-kw"),
        (["--power-cap-kw", "abc"], "--power-cap-kw"),
        (["--hp-min-kw", "-1"], "--hp-min-kw"),
        (["--hp-min-kw", "500"], "--hp-min-kw"),
        (["--hp-lockout-below-c", "nan"], "--hp-lockout-below-c"),
        (["--hp-lockout-below-c", "5", "--bh-lockout-above-c", "0"], "--bh-lockout-above-c"),
        (["--away", "1:0@15"], "--away"),
        (["--away", "0:1"], "--away"),
        (["--away", "0:3@15"], "--away"),
        (["--away", "0:1@25"], "--away"),
        (["--hold", "2:5@40"], "--hold"),
        (["--hold", "x:5@21"], "--hold"),
    ],
)
def test_bad_values_give_one_line_naming_the_option(
    runner: CliRunner, tmp_path: Path, args: list[str], option: str
) -> None:
    result = runner.invoke(app, ["simulate", "--days", "2", *args, "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and option in lines[0], result.output


def test_cli_prints_a_line_per_feature(runner: CliRunner, tmp_path: Path) -> None:
    args = ["simulate", "--controller", "mpc", "--days", "1", "--warmup-hours", "0"]
    bal = f"{_day_t_out_quantile(0.5):.1f}"
    args += ["--power-cap-kw", "5", "--bh-lockout-above-c", bal, "--hold", "10:14@22"]
    result = runner.invoke(app, [*args, "--out", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    assert "mpc: power cap — max total power" in result.output
    assert f"mpc: backup lockout above {float(bal):g} °C — 0.00 kWh" in result.output
    assert "mpc: hold — mean" in result.output


def test_away_is_one_sided_the_house_coasts_and_is_warm_again_at_the_return() -> None:
    """15 °C away from 08:00 to the 06:00 comfort step (18 → 21 °C) next morning, w_c = 2.

    Measured: the true indoor temperature at the return instant (``away0_return_c``) and
    the energy of the steps inside the away period (``away0_kwh``), against the same MPC
    never away (the schedule's own 06:00 step) and against the away target tracked
    symmetrically (the same period given as a hold, which the plan tracks both ways)."""
    weights = CostWeights(w_c=2.0)
    period = Override(T0_H + 8.0, T0_H + 30.0, 15.0)
    assert HOUSE.schedule.at_hours([period.end_h])[0] == 21.0
    away = _run("mpc", 2.0, away=(period,), weights=weights)
    plain = _run("mpc", 2.0, weights=weights)
    symmetric = _run("mpc", 2.0, holds=(period,), weights=weights)
    fx = home_feature_effects(away, Equipment(), HOUSE.schedule, (), (period,))
    base = home_feature_effects(plain, Equipment(), HOUSE.schedule, (), (period,))
    sym = home_feature_effects(symmetric, Equipment(), HOUSE.schedule, (), (period,))
    # Back at the comfort target as well as a house that was never away (the rest of the
    # gap to 21 °C is the MPC's tracking offset and its one-node model of a two-node house).
    assert fx["away0_return_c"] >= base["away0_return_c"] - 0.1
    assert abs(fx["away0_return_c"] - 21.0) <= 0.8
    assert fx["away0_return_c"] > sym["away0_return_c"] + 0.1
    # ... for much less energy than not being away, while never colder than the away target.
    assert fx["away0_kwh"] < 0.85 * base["away0_kwh"]
    inside = period.covers(away.t_h[1:])
    assert float(away.t_in_c[0][1:][inside].min()) >= 15.0 - 0.5
