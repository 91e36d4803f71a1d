"""Repository functions the hourly cycle builds on, on every database back-end."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from sqlalchemy.orm import Session

from controller.resample import resample_hourly
from controller.units import HOUR_S
from service.core.errors import ConflictError, InvalidError, NotFoundError
from service.repo import buildings, forecasts, keys, params, plans, telemetry
from service.repo.audit import list_audit

T0 = 1_700_000_000 // HOUR_S * HOUR_S


def _building(session: Session, building_id: str = "b1") -> None:
    buildings.create_building(
        session, building_id=building_id, name="B", timezone="UTC", p_hp_max_kw=3, p_bh_max_kw=6
    )


def _sample(ts: int, t_in: float = 20.0, t_out: float = 5.0, q: float = 100.0) -> telemetry.Sample:
    return (ts, t_in, t_out, q, 1.0, 0.0, False)


def test_add_samples_classifies_and_refreshes_hourly(session: Session) -> None:
    _building(session)
    first = [_sample(T0 + 300 * k, t_in=20 + k) for k in range(10)]
    res = telemetry.add_samples(session, building_id="b1", samples=first)
    assert (len(res.accepted), res.duplicates, res.conflicts) == (10, [], [])
    hourly = telemetry.get_hourly(session, building_id="b1", start_ts=T0, end_ts=T0 + 2 * HOUR_S)
    assert_allclose(hourly.coverage, [10 / 12, 0.0])
    assert_allclose(hourly.channel("t_in_c")[0], np.mean([20 + k for k in range(10)]))
    assert_array_equal(hourly.missing, [False, True])

    again = [first[0], _sample(T0, t_in=99.0), _sample(T0 + 3000), _sample(T0 + 3000)]
    res = telemetry.add_samples(session, building_id="b1", samples=again)
    assert (res.accepted, res.duplicates, res.conflicts) == ([2], [0, 3], [1])
    stored = telemetry.get_samples(session, building_id="b1", start_ts=T0, end_ts=T0 + HOUR_S)
    assert len(stored) == 11 and stored[0][1] == 20.0
    ts = np.array([s[0] for s in stored])
    ref = resample_hourly(ts, np.array([s[1:6] for s in stored]))
    hourly = telemetry.get_hourly(session, building_id="b1", start_ts=T0, end_ts=T0 + HOUR_S)
    assert_allclose(hourly.values, ref.values)
    assert telemetry.sample_span(session, building_id="b1") == (T0, T0 + 3000)


def test_forecast_window_prefers_forecasts_then_persistence(session: Session) -> None:
    _building(session)
    day = [
        (T0 - 24 * HOUR_S + 300 * k, 20.0, -3.0 + k / 100, 50.0, 1.0, 0.0, False)
        for k in range(24 * 12)
    ]
    telemetry.add_samples(session, building_id="b1", samples=[tuple(s) for s in day])  # type: ignore[misc]
    forecasts.store_forecast(
        session, building_id="b1", hours=[(T0 + 2 * HOUR_S, 7.0, 300.0)], issued_ts=T0 - 100
    )
    # An older issue must not replace a newer one; a newer one does.
    forecasts.store_forecast(
        session, building_id="b1", hours=[(T0 + 2 * HOUR_S, 1.0, 1.0)], issued_ts=T0 - 200
    )
    forecasts.store_forecast(
        session, building_id="b1", hours=[(T0 + 3 * HOUR_S, 8.0, 400.0)], issued_ts=T0 - 50
    )
    win = forecasts.forecast_window(session, building_id="b1", at_ts=T0 + 10)
    assert_array_equal(win.hour_ts, T0 + HOUR_S * np.arange(24))
    assert win.source[2:4] == ("forecast", "forecast")
    assert_allclose(win.t_out_c[2:4], [7.0, 8.0])
    assert win.source[0] == "persistence"
    expected = np.mean([-3.0 + k / 100 for k in range(12)])
    assert_allclose(win.t_out_c[0], expected)
    assert win.overall_source == "mixed" and win.complete
    empty = forecasts.forecast_window(session, building_id="b1", at_ts=T0 + 30 * 24 * HOUR_S)
    assert set(empty.source) == {"missing"} and not empty.complete
    assert np.isnan(empty.t_out_c).all()


def test_param_versions_are_appended_and_validated(session: Session) -> None:
    _building(session)
    theta = {"C": 5.0, "R_m": 1.0, "R_out": 8.0, "T_m": 20.0, "eta": 0.95, "alpha": 3.0}
    v1 = params.add_param_version(session, building_id="b1", theta_state=theta, reason="initial")
    v2 = params.add_param_version(
        session,
        building_id="b1",
        theta_state={**theta, "C": 6.0},
        theta_cost={"O": 1.0, "R1": 0.1, "R2": 0.2},
        losses={"state": 0.1},
        identifiability={"C": "good"},
        reason="learned",
    )
    assert (v1.version, v2.version) == (1, 2)
    assert params.latest_param_version(session, building_id="b1").theta_state["C"] == 6.0
    assert [v.version for v in params.list_param_versions(session, building_id="b1")] == [2, 1]
    assert [
        v.version for v in params.list_param_versions(session, building_id="b1", before_version=2)
    ] == [1]
    with pytest.raises(InvalidError) as err:
        params.add_param_version(
            session, building_id="b1", theta_state={**theta, "eta": -0.5}, reason="bad"
        )
    assert err.value.errors[0].field == "theta_state.eta"
    assert params.count_param_versions(session) == {"b1": 2}


def test_plans_are_replaced_per_hour(session: Session) -> None:
    _building(session)
    steps = [plans.PlanStep(T0 + HOUR_S * k, 1.0, 0.0, 21.0) for k in range(24)]
    for setpoint in (20.0, 22.0):
        plans.save_plan(
            session,
            building_id="b1",
            hour_ts=T0,
            source="mpc",
            setpoint_c=setpoint,
            p_hp_kw=1.0,
            p_bh_kw=0.0,
            steps=steps,
            reason="test",
        )
    plan = plans.get_plan(session, building_id="b1", hour_ts=T0 + 1800)
    assert plan is not None and plan.setpoint_c == 22.0 and len(plan.steps) == 24
    assert plans.get_plan(session, building_id="b1", hour_ts=T0 + HOUR_S) is None
    with pytest.raises(InvalidError):
        plans.save_plan(
            session, building_id="b1", hour_ts=T0 + 1, source="mpc", setpoint_c=20.0,
            p_hp_kw=None, p_bh_kw=None, steps=[], reason="x",
        )  # fmt: skip


def test_building_state_price_and_keys(session: Session) -> None:
    _building(session)
    with pytest.raises(ConflictError):
        _building(session)
    with pytest.raises(NotFoundError):
        buildings.get_building(session, building_id="nope")
    assert buildings.single_building_id(session) == ("b1", 1)
    change = buildings.set_discomfort_price(session, building_id="b1", w_c=0.5, actor="k1")
    assert change.changed and change.old_w_c == 0.2
    assert not buildings.set_discomfort_price(
        session, building_id="b1", w_c=0.5, actor="k1"
    ).changed
    audit = list_audit(session, building_id="b1")
    assert [(a.actor, a.old_value, a.new_value) for a in audit] == [("k1", 0.2, 0.5)]
    b = buildings.get_building(session, building_id="b1")
    assert b.calibration_needed
    buildings.mark_calibrated(session, building_id="b1")
    buildings.set_learned_until(session, building_id="b1", hour_ts=T0)
    assert (b.calibration_needed, b.calibrated_w_c, b.learned_until_ts) == (False, 0.5, T0)

    row, token = keys.create_key(session, role="gateway", building_id="b1")
    assert keys.verify_key(session, token=token).id == row.id
    assert keys.verify_key(session, token=token + "x") is None
    assert keys.verify_key(session, token="garbage") is None
    assert token not in row.key_hash and len(row.key_hash) == 64
    keys.revoke_key(session, key_id=row.id)
    assert keys.verify_key(session, token=token) is None
    with pytest.raises(InvalidError):
        keys.create_key(session, role="homeowner")
    with pytest.raises(NotFoundError):
        keys.create_key(session, role="operator", building_id="nope")
    assert not keys.has_operator_key(session)
    assert math.isclose(b.w_c, 0.5)
