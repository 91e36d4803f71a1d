"""Bulk reads and writes of the fleet cycle: a chunk's inputs equal each building's read
alone and independent references, a bad building costs only itself, the statements per
chunk do not grow with the buildings, and the vectorised pieces (stuck hours, fallback
schedule, stale-hour refresh) equal their per-building definitions.

Buildings are clones of one fitted house (test_fleet), each given its own home data.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal
from sqlalchemy import Engine, delete, event, select, text, update
from sqlalchemy.orm import Session, sessionmaker

import service.cycle.storage.writes as store
from controller.resample import HourlySeries, resample_hourly
from controller.units import HOUR_S
from service.actions import fallback_action, fallback_schedule
from service.cycle.scheduling.fleet_hour import run_batch
from service.cycle.scheduling.runner import run_cycle
from service.cycle.storage.bulk_inputs import refresh_chunk
from service.cycle.storage.inputs import CycleInputs, load_inputs, load_inputs_many
from service.cycle.storage.late_samples import stale_hours
from service.cycle.storage.readings import STUCK_S, stuck_hours
from service.cycle.timing import PhaseTimer
from service.db.engine import make_engine
from service.db.models import Building, ParamVersion, Plan, Telemetry, TelemetryHourly
from service.db.session import make_sessionmaker
from service.plan_events import add_listener, remove_listener
from service.repo.buildings import create_building
from service.repo.forecasts import forecast_window, store_forecast
from service.repo.home import add_away, overrides, start_hold, store_prices
from service.repo.telemetry import add_samples, get_samples
from tests.helpers.cycle import FIT_H, fast_settings, new_building, thermostat_samples
from tests.helpers.database import clone_building, raw_insert

HOUR = FIT_H + HOUR_S  # the hour after the first fit
CLONES = ("h2", "h3", "h4", "h5", "h6")


@pytest.fixture
def fleet(db_url: str) -> Iterator[tuple[Engine, sessionmaker[Session], str]]:
    """h1 fitted at FIT_H and five clones of it (same telemetry, version and plan)."""
    engine = make_engine(db_url)
    factory = make_sessionmaker(engine)
    new_building(factory, "h1", thermostat_samples(5))
    first = run_cycle(factory, building_id="h1", at_ts=FIT_H, settings=fast_settings(db_url))
    assert first.source == "mpc", first.reason
    for b in CLONES:
        clone_building(engine, "h1", b)
    yield engine, factory, db_url
    engine.dispose()


def _home_data(engine: Engine, factory: sessionmaker[Session]) -> None:
    """h2 a hold; h3 an away period and posted prices; h4 a partial stored forecast and a
    backup lockout; h5 no parameter version; h6 no samples in the last six hours."""
    with factory() as s:
        start_hold(s, building_id="h2", setpoint_c=23.0, start_ts=HOUR - 2 * HOUR_S,
                   end_ts=HOUR + 5 * HOUR_S, actor="t")  # fmt: skip
        add_away(s, building_id="h3", setpoint_c=14.0, start_ts=HOUR + 3 * HOUR_S,
                 end_ts=HOUR + 10 * HOUR_S, actor="t", now_ts=HOUR - HOUR_S)  # fmt: skip
        store_prices(s, building_id="h3", actor="t", now_ts=HOUR - HOUR_S,
                     prices=[(HOUR + k * HOUR_S, 0.1 + 0.02 * k) for k in range(12)])  # fmt: skip
        store_forecast(
            s, building_id="h4", issued_ts=HOUR - HOUR_S,
            hours=[(HOUR + k * HOUR_S, -3.0 + k, 10.0 * k) for k in range(6)],
        )  # fmt: skip
        b4 = s.get(Building, "h4")
        assert b4 is not None
        b4.bh_lockout_above_c = 2.0
        s.execute(delete(ParamVersion).where(ParamVersion.building_id == "h5"))
        s.execute(
            delete(Telemetry).where(
                Telemetry.building_id == "h6", Telemetry.ts >= HOUR - 7 * HOUR_S
            )
        )
        s.commit()


def _same(a: Any, b: Any, where: str) -> None:
    if isinstance(a, np.ndarray):
        assert_array_equal(a, b, err_msg=where)
    elif dataclasses.is_dataclass(a) and not isinstance(a, type):
        for f in dataclasses.fields(a):
            _same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    else:
        assert a == b, where


def test_a_chunks_inputs_equal_each_buildings_own_and_the_stored_data(
    fleet: tuple[Engine, sessionmaker[Session], str],
) -> None:
    engine, factory, url = fleet
    _home_data(engine, factory)
    settings = fast_settings(url)
    ids = ["h1", *CLONES, "nope"]
    with factory() as s:
        many, errors = load_inputs_many(
            s, building_ids=ids, hour_ts=HOUR, settings=settings, timer=PhaseTimer()
        )
    assert set(many) == {"h1", *CLONES} and set(errors) == {"nope"}
    alone: dict[str, CycleInputs] = {}
    for b in many:
        with factory() as s:
            alone[b] = load_inputs(
                s, building_id=b, hour_ts=HOUR, settings=settings, timer=PhaseTimer()
            )
        _same(many[b], alone[b], b)
    ends = HOUR + HOUR_S * np.arange(1, 25)
    # Independent references, from the stored rows.
    src = many["h2"].plan_target_source
    assert src == tuple("hold" if e < HOUR + 5 * HOUR_S else "schedule" for e in ends)
    assert_allclose(many["h2"].plan_target_c[:4], 23.0)
    assert many["h3"].plan_target_source[2:9] == ("away",) * 7
    assert_allclose(many["h3"].plan_target_c[2:9], 14.0)
    assert many["h3"].prices_posted and not many["h1"].prices_posted
    price = many["h3"].plan_price_usd_per_kwh
    assert price is not None
    assert_allclose(price[:12], 0.1 + 0.02 * np.arange(12))
    with factory() as s:
        w_e = s.scalar(select(Building.w_e).where(Building.id == "h3"))
        (hourly_t,) = s.execute(
            select(TelemetryHourly.t_out_c).where(
                TelemetryHourly.building_id == "h1", TelemetryHourly.hour_ts == HOUR - 24 * HOUR_S
            )
        ).one()
        newest = s.scalar(text("SELECT max(ts) FROM telemetry WHERE building_id = 'h6'"))
        prev = s.get(Plan, ("h1", FIT_H))
        assert prev is not None
        rows = s.execute(
            text("SELECT hour_ts, t_in_c FROM telemetry_hourly WHERE building_id = 'h1'")
        ).all()
    assert w_e is not None
    assert_allclose(price[12:], w_e)
    fc4 = many["h4"].forecast
    assert fc4.source == ("forecast",) * 6 + ("persistence",) * 18
    assert_allclose(fc4.t_out_c[:6], -3.0 + np.arange(6))
    assert many["h1"].forecast.source == ("persistence",) * 24
    assert many["h1"].forecast.t_out_c[0] == pytest.approx(hourly_t)
    assert many["h5"].version is None and not many["h5"].fitted
    assert many["h1"].version is not None and many["h1"].fitted
    assert many["h6"].x0_c is None and many["h6"].newest_sample_ts == newest
    assert many["h6"].reading_problem is None
    u = np.array([[st["p_hp_kw"], st["p_bh_kw"]] for st in prev.steps])
    previous_u = many["h1"].previous_u_kw
    assert previous_u is not None
    assert_allclose(previous_u, np.concatenate([u[1:], u[-1:]]))
    history = many["h1"].history
    by_hour = {int(h): t for h, t in rows}
    covered = ~history.missing
    expected = [by_hour[int(h)] for h in history.hour_ts[covered]]
    assert_allclose(history.channel("t_in_c")[covered], expected)


def _count_statements(engine: Engine) -> tuple[list[str], Any]:
    seen: list[str] = []

    def count(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        seen.append(statement)

    event.listen(engine, "before_cursor_execute", count)
    return seen, count


def test_statements_per_chunk_do_not_grow_with_the_buildings(
    fleet: tuple[Engine, sessionmaker[Session], str],
) -> None:
    engine, factory, url = fleet
    settings = fast_settings(url)
    counts = []
    for chunk in (["h1", "h2"], ["h3", "h4", "h5", "h6"]):
        seen, listener = _count_statements(engine)
        try:
            report = run_batch(factory, building_ids=chunk, at_ts=HOUR, settings=settings)
        finally:
            event.remove(engine, "before_cursor_execute", listener)
        assert [o.source for o in report.outcomes] == ["mpc"] * len(chunk)
        assert report.outcomes[0].learning.get("new_version") is not None
        counts.append(len(seen))
    assert counts[0] == counts[1] and counts[0] > 0, counts


def test_bad_buildings_cost_only_themselves(
    fleet: tuple[Engine, sessionmaker[Session], str], monkeypatch: pytest.MonkeyPatch
) -> None:
    engine, factory, url = fleet
    with engine.begin() as conn:
        # h2: a thermostat stuck at one value for the last seven hours.
        conn.execute(
            update(Telemetry)
            .where(Telemetry.building_id == "h2", Telemetry.ts >= HOUR - 7 * HOUR_S)
            .values(t_in_c=20.5)
        )
        # h3: a broken comfort schedule (no hour has a setpoint): its inputs fail.
        conn.execute(update(Building).where(Building.id == "h3").values(comfort_schedule_c=[]))
    real = store._mpc_plan

    def mpc_plan(inputs: CycleInputs, *args: Any) -> dict[str, Any]:
        if inputs.building_id == "h4":
            raise RuntimeError("injected write failure")
        return real(inputs, *args)

    monkeypatch.setattr(store, "_mpc_plan", mpc_plan)
    heard: list[frozenset[str]] = []
    add_listener(heard.append)
    try:
        report = run_batch(
            factory, building_ids=["h1", *CLONES], at_ts=HOUR, settings=fast_settings(url)
        )
    finally:
        remove_listener(heard.append)
    out = {o.building_id: o for o in report.outcomes}
    assert set(report.skipped) == {"h3", "h4"}
    # The weekly schedule table of 0 setpoints cannot be read: its inputs fail, alone.
    assert isinstance(report.skipped["h3"], ValueError)
    assert out["h2"].source == "fallback" and out["h2"].learning["fallback_kind"] == (
        "implausible-temperature"
    )
    assert {b: out[b].source for b in ("h1", "h5", "h6")} == dict.fromkeys(
        ("h1", "h5", "h6"), "mpc"
    )
    with factory() as s:
        plans = {
            p.building_id: p.source for p in s.scalars(select(Plan).where(Plan.hour_ts == HOUR))
        }
    assert plans == {"h1": "mpc", "h2": "fallback", "h5": "mpc", "h6": "mpc"}
    # The bulk write failed as a whole; each building's commit was announced alone.
    assert heard == [frozenset({b}) for b in ("h1", "h2", "h5", "h6")]


def test_a_chunks_write_is_announced_once_and_a_rerun_replaces_plans(
    fleet: tuple[Engine, sessionmaker[Session], str],
) -> None:
    _, factory, url = fleet
    heard: list[frozenset[str]] = []
    add_listener(heard.append)
    try:
        first = run_batch(
            factory, building_ids=["h1", "h2"], at_ts=HOUR, settings=fast_settings(url)
        )
        again = run_batch(
            factory, building_ids=["h1", "h2"], at_ts=HOUR, settings=fast_settings(url)
        )
    finally:
        remove_listener(heard.append)
    assert heard == [frozenset({"h1", "h2"})] * 2
    assert all(o.learning.get("new_version") == 2 for o in first.outcomes)
    # Learning does not repeat: the re-run plans with the version the first run made.
    assert all("new_version" not in o.learning for o in again.outcomes)
    assert [o.param_version for o in again.outcomes] == [2, 2]
    with factory() as s:
        n = s.scalar(text("SELECT count(*) FROM plans WHERE hour_ts = :h"), {"h": HOUR})
        v = s.scalar(text("SELECT count(*) FROM param_versions WHERE building_id = 'h1'"))
    assert (n, v) == (2, 2)


def _stuck_reference(series: HourlySeries) -> np.ndarray:
    """The stuck rule as first written: one run at a time."""
    t_in, t_out = series.channel("t_in_c"), series.channel("t_out_c")
    power = series.channel("p_hp_kw") + series.channel("p_bh_kw")
    out = np.zeros(len(series), dtype=bool)
    start = 0
    for k in range(1, len(series) + 1):
        same = (
            k < len(series)
            and not series.missing[k]
            and not series.missing[start]
            and t_in[k] == t_in[start]
        )
        if same:
            continue
        drivers = set(zip(np.round(t_out[start:k], 1), np.round(power[start:k], 2), strict=True))
        if not series.missing[start] and (k - start) * 3600 >= STUCK_S and len(drivers) > 1:
            out[start:k] = True
        start = k
    return out


def test_vectorised_stuck_hours_equal_the_run_by_run_rule() -> None:
    rng = np.random.default_rng(7)
    found = 0
    for trial in range(600):
        n = int(rng.integers(0, 30))
        vals = rng.choice([20.0, 21.0], (n, 5))
        vals[:, 1] = rng.choice([1.0, 2.0, np.nan], n, p=[0.45, 0.45, 0.1]) if trial % 3 else 1.0
        vals[:, 3] = rng.choice([0.0, 1.0], n) if trial % 5 else 0.0
        missing = rng.random(n) < (0.1 if trial % 4 else 0.0)
        vals[missing] = np.nan
        series = HourlySeries(
            HOUR_S * np.arange(n, dtype=np.int64), vals, np.ones(n), np.ones(n, dtype=np.int64),
            missing, np.zeros(n, dtype=bool),
        )  # fmt: skip
        ref = _stuck_reference(series)
        found += int(ref.any())
        assert_array_equal(stuck_hours(series), ref, err_msg=f"trial {trial}")
    assert found > 20  # the draws do exercise stuck runs


def test_the_chunks_fallback_equals_the_action_modules(
    fleet: tuple[Engine, sessionmaker[Session], str],
) -> None:
    engine, factory, _ = fleet
    _home_data(engine, factory)
    with factory() as s:
        start_hold(s, building_id="h4", setpoint_c=22.5, start_ts=HOUR + 1800,
                   end_ts=HOUR + 3 * HOUR_S, actor="t")  # fmt: skip
        s.commit()
    with factory() as s:
        for b in ("h1", "h2", "h3", "h4"):
            building = s.get(Building, b)
            assert building is not None
            for at in (HOUR, HOUR + 2400):
                ov = overrides(s, building_id=b, start_ts=HOUR, end_ts=HOUR + 24 * HOUR_S)
                fc = forecast_window(s, building_id=b, at_ts=HOUR)
                mine = fallback_action(building, at_ts=at, reason="r", ov=ov)
                theirs = fallback_action(building, at_ts=at, reason="r", session=s)
                assert mine == theirs, (b, at)
                sched = fallback_schedule(s, building=building, at_ts=at, ov=ov, t_out_c=fc.t_out_c)
                assert sched == fallback_schedule(s, building=building, at_ts=at), (b, at)
    assert any(not step.backup_allowed for step in sched)  # h4's lockout mattered


def test_the_chunks_refresh_finds_exactly_the_stale_hours(session: Session) -> None:
    t0 = 1_700_000_000 // HOUR_S * HOUR_S

    def samples(hour: int, minutes: range, t_in: float) -> list[Any]:
        return [(hour + 60 * m, t_in + m / 100, 2.0, 0.0, 1.0, 0.0, False) for m in minutes]

    for b in ("a", "b", "c"):
        create_building(session, building_id=b, name=b, timezone="UTC", p_hp_max_kw=3,
                        p_bh_max_kw=6)  # fmt: skip
        add_samples(session, building_id=b, samples=samples(t0, range(0, 30, 5), 20.0))
        add_samples(session, building_id=b, samples=samples(t0 + HOUR_S, range(0, 60, 5), 21.0))
    raw_insert(session, "a", samples(t0, range(30, 60, 5), 20.0), 4_000_000_000)  # late
    raw_insert(session, "b", samples(t0 + 2 * HOUR_S, range(0, 60, 5), 22.0), 0)  # no row
    # c: a receipt stamped ahead of the clock that computed its row; the row has every
    # sample, so resampling it would change nothing.
    add_samples(session, building_id="c", samples=samples(t0 + 2 * HOUR_S, range(0, 60, 5), 19.0),
                received_ts=5_000_000_000)  # fmt: skip
    assert set(stale_hours(session, building_id="c", start_ts=t0, end_ts=t0 + 3 * HOUR_S)) == {
        t0 + 2 * HOUR_S
    }
    settings = fast_settings("sqlite://", history_days=3)
    got = refresh_chunk(
        session, ["a", "b", "c"], hour_ts=t0 + 3 * HOUR_S, settings=settings, now_ts=5
    )
    assert got == {"a": [t0], "b": [t0 + 2 * HOUR_S]}
    row_c = session.get(TelemetryHourly, ("c", t0 + 2 * HOUR_S))
    assert row_c is not None and row_c.n_samples == 12 and row_c.t_in_c is not None
    assert_allclose(row_c.t_in_c, np.mean([19.0 + m / 100 for m in range(0, 60, 5)]))
    for b, hour in (("a", t0), ("b", t0 + 2 * HOUR_S)):
        stored = get_samples(session, building_id=b, start_ts=hour, end_ts=hour + HOUR_S)
        ref = resample_hourly(
            np.array([x[0] for x in stored]), np.array([x[1:6] for x in stored]),
            start_hour_s=hour, end_hour_s=hour + HOUR_S,
        )  # fmt: skip
        row = session.get(TelemetryHourly, (b, hour))
        assert row is not None and row.n_samples == 12 and row.t_in_c is not None
        assert_allclose(row.t_in_c, ref.values[0, 0])
        assert row.computed_ts == (4_000_000_000 if b == "a" else 5)
    assert (
        refresh_chunk(
            session, ["a", "b", "c"], hour_ts=t0 + 3 * HOUR_S, settings=settings, now_ts=6
        )
        == {}
    )
