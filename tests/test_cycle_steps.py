"""Pieces of the cycle: late samples folded into hourly rows, the plan's sentence, phase
timing."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from sqlalchemy.orm import Session

from controller.resample import resample_hourly
from controller.units import HOUR_S
from service.cycle import timing
from service.cycle.planning.explain import explain_plan
from service.cycle.storage.late_samples import refresh_stale_hours, stale_hours
from service.cycle.timing import PHASES, PhaseTimer
from service.repo.buildings import create_building
from service.repo.telemetry import Sample, add_samples, get_hourly, get_samples

T0 = 1_700_000_000 // HOUR_S * HOUR_S


def _samples(hour: int, minutes: range, t_in: float) -> list[Sample]:
    return [(hour + 60 * m, t_in + m / 100, 2.0, 0.0, 1.0, 0.0, False) for m in minutes]


def _raw_insert(session: Session, samples: list[Sample], received_ts: int) -> None:
    # A bulk load that bypasses ingest: no hourly refresh.
    conn = session.connection()
    mark = "?" if conn.dialect.paramstyle == "qmark" else "%s"
    columns = "building_id, ts, t_in_c, t_out_c, q_sol_wm2, p_hp_kw, p_bh_kw, defrost, received_ts"
    conn.exec_driver_sql(
        f"INSERT INTO telemetry ({columns}) VALUES ({', '.join([mark] * 9)})",
        [("b1", *s, received_ts) for s in samples],
    )


def test_late_samples_are_folded_in_and_only_stale_hours_touched(session: Session) -> None:
    create_building(
        session, building_id="b1", name="B", timezone="UTC", p_hp_max_kw=3, p_bh_max_kw=6
    )
    add_samples(session, building_id="b1", samples=_samples(T0, range(0, 30, 5), 20.0))
    add_samples(session, building_id="b1", samples=_samples(T0 + HOUR_S, range(0, 60, 5), 21.0))
    before = get_hourly(session, building_id="b1", start_ts=T0, end_ts=T0 + 3 * HOUR_S)
    assert before.n_samples.tolist() == [6, 12, 0]
    # The rest of the first hour arrives late; the third hour's samples only by bulk load.
    late = 4_000_000_000
    _raw_insert(session, _samples(T0, range(30, 60, 5), 20.0), late)
    _raw_insert(session, _samples(T0 + 2 * HOUR_S, range(0, 60, 5), 22.0), 0)
    assert sorted(stale_hours(session, building_id="b1", start_ts=T0, end_ts=T0 + 3 * HOUR_S)) == [
        T0,
        T0 + 2 * HOUR_S,
    ]
    # Only closed hours before the cycle's hour are looked at.
    assert refresh_stale_hours(
        session, building_id="b1", start_ts=T0, end_ts=T0 + 2 * HOUR_S, min_coverage=0.75, now_ts=0
    ) == [T0]
    after = get_hourly(session, building_id="b1", start_ts=T0, end_ts=T0 + 3 * HOUR_S)
    assert after.n_samples.tolist() == [12, 12, 0]
    stored = get_samples(session, building_id="b1", start_ts=T0, end_ts=T0 + HOUR_S)
    ref = resample_hourly(
        np.array([s[0] for s in stored]), np.array([s[1:6] for s in stored]), start_hour_s=T0
    )
    assert_allclose(after.values[0], ref.values[0])
    assert_allclose(after.values[1], before.values[1])  # untouched
    # Stamped with the newest receipt, the hour is not stale again.
    assert stale_hours(session, building_id="b1", start_ts=T0, end_ts=T0 + 2 * HOUR_S) == {}


def test_the_reason_describes_the_first_hour_of_the_plan() -> None:
    hour = T0 - T0 % 86_400 + 4 * HOUR_S  # 04:00 UTC
    target = np.array([18.0] * 1 + [21.0] * 16 + [18.0] * 7)  # steps end 05:00, 06:00, …
    x = np.full(24, 21.0)
    u = np.zeros((24, 2))
    u[0] = [2.5, 0.0]
    x[0] = 19.0
    text = explain_plan(
        hour_ts=hour, x_c=x, u_kw=u, target_c=target, x0_c=18.0, p_hp_max_kw=3.0,
        timezone="UTC",
    )  # fmt: skip
    assert text == (
        "Heat pump at 2.5 kW: pre-heating before the 06:00 comfort step to 21 °C; "
        "backup off: the heat pump covers the load."
    )
    u[0] = [3.0, 2.0]
    x[0] = 17.0
    text = explain_plan(
        hour_ts=hour, x_c=x, u_kw=u, target_c=np.full(24, 21.0), x0_c=16.0, p_hp_max_kw=3.0,
        timezone="Europe/Berlin", persistence_hours=24,
    )  # fmt: skip
    assert text == (
        "Heat pump at 3.0 kW: recovering toward 21 °C from 16.0 °C; backup heater at 2.0 kW: "
        "the heat pump alone is at its limit; weather for 24 of 24 h from persistence."
    )
    u[0] = [0.0, 0.0]
    x[0] = 20.2
    text = explain_plan(
        hour_ts=hour, x_c=x, u_kw=u, target_c=np.full(24, 19.0), x0_c=20.5, p_hp_max_kw=3.0,
        timezone="UTC",
    )  # fmt: skip
    assert text.startswith("Heat pump off: coasting above the 19 °C target (20.2 °C expected")


def test_nested_phases_are_counted_once(monkeypatch: pytest.MonkeyPatch) -> None:
    now = [0.0]
    monkeypatch.setattr(timing.time, "perf_counter", lambda: now[0])
    timer = PhaseTimer()
    with timer.phase("load"):
        now[0] += 2.0
        with timer.phase("forecast"):
            now[0] += 5.0
        now[0] += 1.0
    assert set(timer.seconds) == set(PHASES)
    assert (timer.seconds["load"], timer.seconds["forecast"], timer.total_s) == (3.0, 5.0, 8.0)
