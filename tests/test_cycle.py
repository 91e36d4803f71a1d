"""The hourly cycle on a database: first fit, plans, fallbacks, watermark, recalibration.

The telemetry is a simulated house (the shipped example: second thermal-mass node,
internal gains, sensor noise) under the reactive PI thermostat, 5-minute samples, with
the pvlib-shipped TMY3 weather (built by :mod:`tests.helpers.cycle`).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from controller.model.params import ParamBounds, ThermalParams
from controller.model.thermal import simulate_hours
from controller.setpoint import SetpointConfig, hour_setpoint, round_setpoint
from controller.units import HOUR_S
from service.core.settings import Settings
from service.cycle.scheduling.runner import run_cycle, run_due_cycles
from service.db.engine import make_engine
from service.db.models import Building, CycleRun
from service.db.session import make_sessionmaker
from service.repo.buildings import set_discomfort_price
from service.repo.forecasts import store_forecast
from service.repo.telemetry import add_samples
from tests.helpers.cycle import (
    FIT_H,
    HOUSE,
    START,
    building_row,
    fast_settings,
    new_building,
    plan_row,
    thermostat_samples,
    versions,
)


@pytest.fixture
def fitted(fitted_template: Path, tmp_path: Path) -> Iterator[tuple[sessionmaker[Session], str]]:
    target = tmp_path / "db.sqlite"
    shutil.copyfile(fitted_template, target)
    url = f"sqlite:///{target}"
    engine = make_engine(url)
    yield make_sessionmaker(engine), url
    engine.dispose()


def test_first_fit_publishes_plausible_parameters_and_an_mpc_plan(db_url: str) -> None:
    engine = make_engine(db_url)
    factory = make_sessionmaker(engine)
    try:
        new_building(factory, "h1", thermostat_samples(5))
        out = run_cycle(
            factory, building_id="h1", at_ts=FIT_H + 120, settings=fast_settings(db_url)
        )
        assert (out.source, out.hour_ts, out.param_version) == ("mpc", FIT_H, 1)
        (v,) = versions(factory, "h1")
        assert v.reason == "initial-fit" and v.learned_until_ts == FIT_H - HOUR_S
        theta = ThermalParams.from_dicts([v.theta_state])
        assert bool(ParamBounds().contains(theta)[0])
        assert v.theta_cost is not None and all(x > 0 for x in v.theta_cost.values())
        assert v.losses is not None and v.losses["state_multi_step_c2"] < 0.5
        assert v.identifiability is not None and "summary" in v.identifiability
        b = building_row(factory, "h1")
        assert b.learned_until_ts == FIT_H - HOUR_S and not b.calibration_needed
        assert b.calibrated_w_c == b.w_c

        plan = plan_row(factory, "h1", FIT_H)
        assert plan.source == "mpc" and plan.param_version == 1 and len(plan.steps) == 24
        assert plan.forecast_sources == ["persistence"] * 24
        x = np.array([s["t_in_c"] for s in plan.steps])
        u = np.array([[s["p_hp_kw"], s["p_bh_kw"]] for s in plan.steps])
        assert (plan.p_hp_kw, plan.p_bh_kw) == tuple(u[0])
        assert ((u >= 0) & (u <= np.array([3.0, 6.0]) + 1e-9)).all()
        # The stored plan obeys the published model on its forecast (persistence: the
        # same hours one day earlier) from the newest indoor sample.
        samples = thermostat_samples(5)
        x0 = [s for s in samples if s[0] < FIT_H][-1][1]
        day = [s for s in samples if FIT_H - 24 * HOUR_S <= s[0] < FIT_H]
        t_out = np.array([s[2] for s in day]).reshape(24, 12).mean(1)
        q_sol = np.array([s[3] for s in day]).reshape(24, 12).mean(1)

        def row(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(a, dtype=torch.float64)[None]

        ref = simulate_hours(
            theta, torch.tensor([x0], dtype=torch.float64), row(u), row(t_out), row(q_sol)
        )
        assert_allclose(x, ref[0].numpy(), atol=0.02)
        # The setpoint is the one a thermostat needs to realise the first hour.
        served = hour_setpoint(
            x0, float(x[0]), float(u[0, 0]), float(u[0, 1]), 3.0, 6.0, SetpointConfig(step_c=0.0)
        )
        assert plan.setpoint_c == pytest.approx(served.setpoint_c, abs=1e-3)
        assert plan.reason.endswith(f"({served.mode}).")
        # The cycle answers what /action serves: the stored setpoint rounded to the step.
        step = Settings().setpoint_step_c
        assert out.action_json()["setpoint_c"] == round_setpoint(plan.setpoint_c, step, "nearest")
        assert set(out.phases_s) >= {"resample", "fit", "learn", "calibrate", "forecast"}
        assert out.phases_s["fit"] > 0 and out.phases_s["learn"] == 0
        with factory() as s:
            run = s.get(CycleRun, ("h1", FIT_H))
            assert run is not None and run.source == "mpc" and run.param_version == 1
    finally:
        engine.dispose()


def test_too_little_history_falls_back_with_the_reason(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    from service.db.migrate import upgrade_url

    upgrade_url(url)
    engine = make_engine(url)
    factory = make_sessionmaker(engine)
    try:
        new_building(factory, "h1", thermostat_samples(5)[: 12 * 48])
        out = run_cycle(
            factory, building_id="h1", at_ts=START + 48 * HOUR_S, settings=fast_settings(url)
        )
        assert out.source == "fallback" and out.param_version is None
        assert "not enough history" in out.reason and "48 of 72 hours" in out.reason
        assert versions(factory, "h1") == []
        plan = plan_row(factory, "h1", START + 48 * HOUR_S)
        assert plan.source == "fallback" and plan.reason == out.reason
        # The fallback is the comfort schedule: 21 °C from 06:00 local.
        assert [s["t_in_c"] for s in plan.steps][:7] == [18.0] * 6 + [21.0]
        assert out.learning["fallback_kind"] == "not-enough-history"
    finally:
        engine.dispose()


def test_no_fresh_temperature_falls_back_but_keeps_the_fit(tmp_path: Path) -> None:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    from service.db.migrate import upgrade_url

    upgrade_url(url)
    engine = make_engine(url)
    factory = make_sessionmaker(engine)
    try:
        # The gateway went quiet 20 minutes before the hour.
        samples = [s for s in thermostat_samples(5) if s[0] < FIT_H - 20 * 60]
        new_building(factory, "h1", samples)
        out = run_cycle(factory, building_id="h1", at_ts=FIT_H, settings=fast_settings(url))
        assert out.source == "fallback" and "no fresh indoor temperature" in out.reason
        assert [v.reason for v in versions(factory, "h1")] == ["initial-fit"]
        assert building_row(factory, "h1").learned_until_ts == FIT_H - HOUR_S
    finally:
        engine.dispose()


def test_rerun_does_not_learn_again_and_replaces_the_plan(
    fitted: tuple[sessionmaker[Session], str],
) -> None:
    factory, url = fitted
    settings = fast_settings(url)
    hour = FIT_H + HOUR_S
    first = run_cycle(factory, building_id="h1", at_ts=hour, settings=settings)
    assert first.source == "mpc"
    assert first.learning["online_update"]["status"] in ("accepted", "rejected")
    assert first.learning["calibration"]["status"] == "stepped"  # online mode
    after_first = versions(factory, "h1")
    assert len(after_first) == 2 and "online-calibration" in after_first[-1].reason
    assert building_row(factory, "h1").learned_until_ts == hour - HOUR_S
    old = plan_row(factory, "h1", hour)
    assert old.forecast_sources == ["persistence"] * 24

    with factory() as s:  # a forecast arrives; the re-run must plan with it
        rows = [(hour + k * HOUR_S, -5.0, 0.0) for k in range(24)]
        store_forecast(s, building_id="h1", hours=rows, issued_ts=hour)
        s.commit()
    again = run_cycle(factory, building_id="h1", at_ts=hour + 600, settings=settings)
    assert "online_update" not in again.learning and "calibration" not in again.learning
    assert len(versions(factory, "h1")) == 2 and again.param_version == first.param_version
    assert building_row(factory, "h1").learned_until_ts == hour - HOUR_S
    new = plan_row(factory, "h1", hour)
    assert new.forecast_sources == ["forecast"] * 24
    # −5 °C all day instead of yesterday's weather: more heat is planned.
    assert sum(s["p_hp_kw"] for s in new.steps) > sum(s["p_hp_kw"] for s in old.steps)
    with factory() as s:
        assert s.scalar(select(func.count()).select_from(CycleRun)) == 2


def test_a_price_change_in_initial_mode_recalibrates_exactly_once(
    fitted: tuple[sessionmaker[Session], str],
) -> None:
    factory, url = fitted
    settings = fast_settings(url)
    with factory() as s:
        b = s.get(Building, "h1")
        assert b is not None
        b.calibration_mode = "initial"
        s.commit()
    out = run_cycle(factory, building_id="h1", at_ts=FIT_H + HOUR_S, settings=settings)
    assert "calibration" not in out.learning  # no price change, no step in initial mode
    cost_before = versions(factory, "h1")[-1].theta_cost
    with factory() as s:
        set_discomfort_price(s, building_id="h1", w_c=2.0, actor="test")
        s.commit()
    assert building_row(factory, "h1").calibration_needed
    out = run_cycle(factory, building_id="h1", at_ts=FIT_H + 2 * HOUR_S, settings=settings)
    assert out.learning["calibration"]["status"] == "recalibrated", out.learning
    assert out.learning["calibration"]["weights"][0] == 2.0
    b = building_row(factory, "h1")
    assert not b.calibration_needed and b.calibrated_w_c == 2.0
    latest = versions(factory, "h1")[-1]
    assert "recalibration" in latest.reason and latest.theta_cost != cost_before
    for k in (3, 4):
        out = run_cycle(factory, building_id="h1", at_ts=FIT_H + k * HOUR_S, settings=settings)
        assert "calibration" not in out.learning
    assert sum("recalibration" in v.reason for v in versions(factory, "h1")) == 1


def test_one_buildings_bad_data_does_not_touch_another(
    fitted_template: Path, tmp_path: Path
) -> None:
    """The same hour of h1 on two copies of its database, one with a broken neighbour."""
    plans = {}
    for name in ("alone", "neighbour"):
        target = tmp_path / f"{name}.db"
        shutil.copyfile(fitted_template, target)
        url = f"sqlite:///{target}"
        engine = make_engine(url)
        factory = make_sessionmaker(engine)
        if name == "neighbour":
            # Enough covered hours, but a gap every 20 hours: no 24-hour window to fit on.
            gappy = [s for s in thermostat_samples(5) if (s[0] - START) // HOUR_S % 20 != 19]
            new_building(factory, "bad", gappy)
        outs = {o.building_id: o for o in run_due_cycles(
            factory, at_ts=FIT_H + HOUR_S, settings=fast_settings(url)
        )}  # fmt: skip
        engine.dispose()
        if name == "neighbour":
            assert outs["bad"].source == "fallback", outs["bad"].reason
            assert "first fit failed" in outs["bad"].reason
        assert outs["h1"].source == "mpc"
        plans[name] = outs["h1"].action_json()["plan"]
    assert plans["alone"] == plans["neighbour"]


def test_an_operators_theta_plans_early_and_starts_the_first_fit(tmp_path: Path) -> None:
    from controller.agent import hourly as agent
    from controller.learning import state_loss
    from service.db.migrate import upgrade_url
    from service.repo.params import add_param_version
    from service.repo.telemetry import get_hourly

    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    upgrade_url(url)
    engine = make_engine(url)
    factory = make_sessionmaker(engine)
    samples = thermostat_samples(5)
    try:
        new_building(factory, "h1", samples[: 12 * 48])
        with factory() as s:
            add_param_version(
                s, building_id="h1", theta_state=HOUSE.theta_state,
                theta_cost={"O": 0.4, "R1": 0.1, "R2": 0.2}, reason="initial, set by operator",
            )  # fmt: skip
            s.commit()
        early = run_cycle(
            factory, building_id="h1", at_ts=START + 48 * HOUR_S, settings=fast_settings(url)
        )
        assert early.source == "mpc" and early.param_version == 1
        assert early.learning["initial_fit"] == "waiting: 48 of 72 hours covered"

        with factory() as s:
            add_samples(
                s, building_id="h1", samples=list(samples[12 * 48 : 12 * 96]), received_ts=0
            )
            s.commit()
        out = run_cycle(factory, building_id="h1", at_ts=FIT_H, settings=fast_settings(url))
        assert out.source == "mpc" and out.param_version == 2
        assert [v.reason for v in versions(factory, "h1")][-1] == "initial-fit"
        # The fit started from the operator's θ_state (no warm start of its own).
        with factory() as s:
            series = get_hourly(
                s, building_id="h1", start_ts=FIT_H - 28 * 24 * HOUR_S, end_ts=FIT_H
            )
        theta = ThermalParams.from_dicts([HOUSE.theta_state])
        ref = state_loss(theta, agent.data_from_series(series), 24)
        assert_allclose(out.learning["initial_fit"]["warm_start_state_c2"], float(ref[0]))
    finally:
        engine.dispose()
