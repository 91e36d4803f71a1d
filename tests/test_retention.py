"""Retention: the purge keeps exactly what the settings say, compacts parameter versions,
reclaims SQLite's space, runs daily in the scheduler, and the cycle still plans after it."""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import Engine, event, insert, select, text
from typer.testing import CliRunner

from controller.model.params import STATE_NAMES
from controller.units import HOUR_S as H
from service.cli.main import _register, app
from service.core.clock import ManualClock
from service.core.settings import CycleSettings, RetentionSettings, Settings
from service.cycle.scheduling.runner import run_cycle
from service.cycle.storage.inputs import INITIAL_FIT
from service.db.engine import make_engine
from service.db.migrate import upgrade
from service.db.models import (
    AuditLog,
    CycleRun,
    EnergyPrice,
    Forecast,
    ParamVersion,
    Plan,
    Telemetry,
    TelemetryHourly,
)
from service.db.session import make_sessionmaker
from service.repo.keys import create_key
from service.repo.params import newest_version_numbers
from service.retention import (
    CALIBRATION_REASONS,
    DAY_S,
    KINDS,
    PurgeTask,
    VersionInfo,
    cutoff_ts,
    ensure_incremental_vacuum,
    purge,
    purge_lock,
    versions_to_keep,
)
from tests.helpers.api import auth
from tests.helpers.cycle import FAST, new_building, thermostat_samples

DAYS = 8
SAMPLES = thermostat_samples(DAYS)
START = SAMPLES[0][0]
END_H = START + DAYS * 24 * H  # the hour planned after the purge
NOW = END_H + 120
RETAIN_CYCLE: dict[str, Any] = {"history_days": 3, "min_history_h": 48}
RETAIN: dict[str, Any] = {
    "telemetry_days": 4,
    "hourly_days": 5,
    "plans_days": 4,
    "cycle_runs_days": 4,
    "audit_days": 6,
    "params_all_days": 2,
}


def _retain_settings(url: str, fast: bool = True) -> Settings:
    """The daemon's settings with short look-backs and retention periods."""
    cycle = {**(FAST if fast else {}), **RETAIN_CYCLE}
    return Settings(
        database_url=url, cycle=CycleSettings(**cycle), retention=RetentionSettings(**RETAIN)
    )


THETA = {n: 1.0 for n in STATE_NAMES}


def _times(engine: Engine, model: Any, column: str, building: str | None = None) -> list[Any]:
    """The times of a table's rows, of one building; or (building, time) of all."""
    col = getattr(model, column)
    with engine.connect() as conn:
        if building is None:
            stmt = select(model.building_id, col).order_by(model.building_id, col)
            return [(str(b), int(t)) for b, t in conn.execute(stmt)]
        stmt = select(col).where(model.building_id == building).order_by(col)
        return [int(t) for t in conn.execute(stmt).scalars()]


def _seed_rows(engine: Engine, building: str) -> None:
    """One row an hour over DAYS days in every purged table except telemetry, and
    parameter versions (three a day) for compaction."""
    hours = [START + k * H for k in range(DAYS * 24)]
    step = {"ts": 0, "p_hp_kw": 0.0, "p_bh_kw": 0.0, "t_in_c": 20.0}
    with engine.begin() as conn:
        conn.execute(insert(TelemetryHourly), [
            {"building_id": building, "hour_ts": h, "t_in_c": 20.0, "t_out_c": 5.0,
             "q_sol_wm2": 0.0, "p_hp_kw": 1.0, "p_bh_kw": 0.0, "coverage": 1.0,
             "n_samples": 12, "missing": False, "defrost": False, "computed_ts": h}
            for h in hours
        ])  # fmt: skip
        conn.execute(insert(Forecast), [
            {"building_id": building, "hour_ts": h, "t_out_c": 5.0, "q_sol_wm2": 0.0,
             "issued_ts": h, "provider": "posted"} for h in hours
        ])  # fmt: skip
        conn.execute(insert(EnergyPrice), [
            {"building_id": building, "hour_ts": h, "usd_per_kwh": 0.2, "received_ts": h}
            for h in hours
        ])  # fmt: skip
        conn.execute(insert(Plan), [
            {"building_id": building, "hour_ts": h, "source": "fallback", "setpoint_c": 20.0,
             "p_hp_kw": None, "p_bh_kw": None, "steps": [step] * 24, "reason": "seeded",
             "param_version": None, "generated_ts": h} for h in hours
        ])  # fmt: skip
        conn.execute(insert(CycleRun), [
            {"building_id": building, "hour_ts": h, "started_ts": h, "finished_ts": h,
             "source": "fallback", "reason": "seeded", "param_version": None,
             "phases": {}, "learning": None} for h in hours
        ])  # fmt: skip
        conn.execute(insert(AuditLog), [
            {"building_id": building, "actor": "cli", "setting": "w_c", "old_value": 1,
             "new_value": 2, "at_ts": h} for h in hours[::6]
        ])  # fmt: skip
        conn.execute(insert(ParamVersion), [
            {"building_id": building, "version": k + 1, "theta_state": THETA,
             "theta_cost": None, "reason": INITIAL_FIT if k == 0 else "online-update",
             "created_ts": START + k * 8 * H, "learned_until_ts": START + k * 8 * H}
            for k in range(DAYS * 3)
        ])  # fmt: skip


def test_purge_keeps_exactly_what_the_settings_say_and_the_cycle_still_plans(
    db_url: str,
) -> None:
    settings = _retain_settings(db_url)
    engine = make_engine(db_url)
    factory = make_sessionmaker(engine)
    try:
        new_building(factory, "h1", SAMPLES)
        new_building(factory, "b2")
        _seed_rows(engine, "b2")
        tables = [(t, c) for k in KINDS for t, c in k.tables]
        purged = (Telemetry, TelemetryHourly, Forecast, EnergyPrice, Plan, CycleRun, AuditLog)
        models = {m.__tablename__: m for m in purged}
        before = {t.name: _times(engine, models[t.name], c) for t, c in tables}
        pv_before = _times(engine, ParamVersion, "version", "b2")

        dry = purge(engine, settings, now_ts=NOW, dry_run=True)
        assert dry.dry_run and dry.total > 0
        assert {t.name: _times(engine, models[t.name], c) for t, c in tables} == before

        done = purge(engine, settings, now_ts=NOW)
        assert done.deleted == dry.deleted
        for kind in KINDS:
            cut = cutoff_ts(NOW, RETAIN[kind.setting])
            assert cut is not None and cut % H == 0 and NOW - cut >= RETAIN[kind.setting] * DAY_S
            for table, column in kind.tables:
                kept = _times(engine, models[table.name], column)
                assert kept == [(b, t) for b, t in before[table.name] if t >= cut], table.name
                assert done.deleted[table.name] == len(before[table.name]) - len(kept)
                assert kept and len(kept) < len(before[table.name]), table.name

        # Versions: the last two days whole, then the last of each UTC day, the first fit.
        with engine.connect() as conn:
            rows = conn.execute(
                select(ParamVersion.version, ParamVersion.created_ts).where(
                    ParamVersion.building_id == "b2"
                )
            ).all()
        kept_v = sorted(int(v) for v, _ in rows)
        recent = NOW - 2 * DAY_S
        created = {k + 1: START + k * 8 * H for k in range(DAYS * 3)}
        last_of_day: dict[int, int] = {}
        for v in pv_before:
            if created[v] < recent:
                last_of_day[created[v] // DAY_S] = v
        expected = {1, max(pv_before), *last_of_day.values()}
        expected |= {v for v in pv_before if created[v] >= recent}
        assert kept_v == sorted(expected)
        assert done.deleted["param_versions"] == len(pv_before) - len(kept_v)
        with factory() as s:  # /metrics reports the versions published, not the rows left
            assert newest_version_numbers(s)["b2"] == max(pv_before)

        again = purge(engine, settings, now_ts=NOW)  # idempotent
        assert again.total == 0

        out = run_cycle(factory, building_id="h1", at_ts=END_H, settings=settings)
        assert out.source == "mpc", out.reason
    finally:
        engine.dispose()


def _info(version: int, day: float, reason: str = "online-update", **kw: Any) -> VersionInfo:
    created = int(day * DAY_S)
    return VersionInfo(
        id=100 + version, version=version, created_ts=created, reason=reason,
        structure=kw.get("structure", (("a", "b"), None)),
        learned_until_ts=kw.get("learned", created),
    )  # fmt: skip


def test_compaction_rules_and_idempotence() -> None:
    v = [
        _info(1, 0.1, INITIAL_FIT),
        _info(2, 0.5),
        _info(3, 0.9),  # last of day 0
        _info(4, 1.2),
        _info(5, 1.3, "online-update+recalibration"),  # a recalibration: kept
        _info(6, 1.4),  # last of day 1
        _info(7, 2.1, structure=(("a", "b", "c"), None)),  # a new structure: kept
        _info(8, 2.2, structure=(("a", "b", "c"), None)),
        _info(9, 2.3, structure=(("a", "b", "c"), ("w",))),  # θ_cost appears: kept
        _info(10, 2.4, structure=(("a", "b", "c"), ("w",))),  # last of day 2
        _info(11, 3.2, learned=None),  # an operator's version, day 3
        _info(12, 9.5),  # recent
        _info(13, 9.6, learned=None),  # recent, the newest
    ]
    now = int(10 * DAY_S)
    keep = versions_to_keep(v, now_ts=now, all_days=1)
    assert sorted(k - 100 for k in keep) == [1, 3, 5, 6, 7, 9, 10, 11, 12, 13]
    left = [x for x in v if x.id in keep]
    assert versions_to_keep(left, now_ts=now, all_days=1) == keep
    assert versions_to_keep(v, now_ts=now, all_days=20) == {x.id for x in v}
    # The version the cycle uses (newest learning watermark) survives even if older.
    w = [_info(1, 0.1, INITIAL_FIT), _info(2, 0.2, learned=int(5 * DAY_S)), _info(3, 0.3),
         _info(4, 0.4, learned=None)]  # fmt: skip
    assert {x.id - 100 for x in w if x.id in versions_to_keep(w, now_ts=now, all_days=1)} == {
        1,
        2,
        4,
    }
    assert INITIAL_FIT in CALIBRATION_REASONS
    assert versions_to_keep([], now_ts=now, all_days=1) == set()


def test_settings_refuse_a_retention_shorter_than_the_history() -> None:
    with pytest.raises(ValueError, match="retention_telemetry_days"):
        Settings(
            cycle=CycleSettings(history_days=28), retention=RetentionSettings(telemetry_days=28)
        )
    with pytest.raises(ValueError, match="retention_hourly_days"):
        Settings(cycle=CycleSettings(history_days=60), retention=RetentionSettings(hourly_days=30))
    with pytest.raises(ValueError, match="retention_cycle_runs_days"):
        Settings(
            cycle=CycleSettings(catch_up_hours=72), retention=RetentionSettings(cycle_runs_days=3)
        )
    keep_all = Settings(retention=RetentionSettings(telemetry_days=0, plans_days=0))
    assert cutoff_ts(10**9, keep_all.retention.telemetry_days) is None
    assert Settings(
        cycle=CycleSettings(history_days=28), retention=RetentionSettings(telemetry_days=29)
    )


def _bulk_db(path: Path, *, auto_vacuum: int | None = None) -> tuple[str, Engine]:
    if auto_vacuum is not None:  # an older file, made before the incremental default
        raw = sqlite3.connect(path)
        raw.execute(f"PRAGMA auto_vacuum={auto_vacuum}")
        raw.execute("CREATE TABLE placeholder (x INTEGER)")
        raw.execute("DROP TABLE placeholder")
        raw.close()
    url = f"sqlite:///{path}"
    engine = make_engine(url)
    upgrade(engine)
    factory = make_sessionmaker(engine)
    new_building(factory, "h1")
    t0 = 1_600_000_000 // H * H
    with engine.begin() as conn:
        conn.execute(insert(Telemetry), [
            {"building_id": "h1", "ts": t0 + 300 * k, "t_in_c": 20.0, "t_out_c": 5.0,
             "q_sol_wm2": 0.0, "p_hp_kw": 1.0, "p_bh_kw": 0.0, "defrost": False,
             "received_ts": 0} for k in range(60_000)
        ])  # fmt: skip
    return url, engine


def test_sqlite_space_is_reclaimed(tmp_path: Path) -> None:
    url, engine = _bulk_db(tmp_path / "big.db")
    path = tmp_path / "big.db"
    try:
        with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
            conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
        size = path.stat().st_size
        report = purge(engine, Settings(database_url=url), now_ts=1_600_000_000 + 400 * DAY_S)
        assert report.deleted["telemetry"] == 60_000
        assert report.size_before_bytes is not None and report.size_after_bytes is not None
        assert report.size_after_bytes < report.size_before_bytes
        assert path.stat().st_size < size / 3
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA freelist_count")).scalar() == 0
            assert conn.execute(text("PRAGMA integrity_check")).scalar() == "ok"
    finally:
        engine.dispose()


def test_an_older_sqlite_file_is_switched_to_incremental_vacuum(tmp_path: Path) -> None:
    url, engine = _bulk_db(tmp_path / "old.db", auto_vacuum=0)
    try:
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA auto_vacuum")).scalar() == 0
        assert ensure_incremental_vacuum(engine)
        assert not ensure_incremental_vacuum(engine)  # once
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA auto_vacuum")).scalar() == 2
            assert conn.execute(text("SELECT count(*) FROM telemetry")).scalar() == 60_000
        purge(engine, Settings(database_url=url), now_ts=1_600_000_000 + 400 * DAY_S)
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA freelist_count")).scalar() == 0
    finally:
        engine.dispose()


def test_the_scheduler_purges_once_a_day(db_url: str) -> None:
    from service.cycle.scheduling.scheduler import HourlyScheduler

    settings = _retain_settings(db_url, fast=False)
    engine = make_engine(db_url)
    factory = make_sessionmaker(engine)
    try:
        new_building(factory, "b2")
        _seed_rows(engine, "b2")
        clock = ManualClock(NOW)
        sched = HourlyScheduler(factory, settings, clock, catch_up_hours=0)
        assert isinstance(sched.purge, PurgeTask)
        first = sched.purge.run_if_due(clock.now_ts())
        assert first is not None and first.deleted["plans"] > 0
        assert sched.purge.run_if_due(clock.now_ts() + 3600) is None  # same UTC day
        clock.set(NOW + DAY_S)
        nxt = sched.purge.run_if_due(clock.now_ts())
        assert nxt is not None and nxt.deleted["plans"] == 24  # one more day's rows
        off = PurgeTask(
            engine,
            settings.model_copy(
                update={"retention": settings.retention.model_copy(update={"purge_enabled": False})}
            ),
        )
        assert off.run_if_due(NOW + 5 * DAY_S) is None
    finally:
        engine.dispose()


@pytest.mark.postgres
def test_one_purge_at_a_time_on_postgresql(postgres_migrated_url: str) -> None:
    engine = make_engine(postgres_migrated_url)
    try:
        with purge_lock(engine) as first:
            assert first
            report = purge(engine, Settings(database_url=postgres_migrated_url), now_ts=NOW)
            assert report.skipped and report.total == 0
            assert report.lines() == [f"purge skipped: {report.skipped}"]
        with purge_lock(engine) as again:
            assert again
    finally:
        engine.dispose()


def test_cli_purge_prints_what_it_deletes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    url, engine = _bulk_db(tmp_path / "cli.db")
    engine.dispose()
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", url)
    for name, value in FAST.items():
        monkeypatch.setenv(f"BLDGCTL_CYCLE_{name.upper()}", str(value))
    _register()
    dry = CliRunner().invoke(app, ["db", "purge", "--dry-run"])
    assert dry.exit_code == 0, dry.output
    assert "telemetry: would delete 60000 row(s) (before " in dry.stdout
    assert "total: would delete 60000 row(s)" in dry.stdout
    real = CliRunner().invoke(app, ["db", "purge"])
    assert real.exit_code == 0, real.output
    assert "telemetry: deleted 60000 row(s)" in real.stdout and "database file:" in real.stdout
    assert "total: deleted 0 row(s)" in CliRunner().invoke(app, ["db", "purge"]).stdout


def test_cli_purge_vacuum_converts_an_older_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    url, engine = _bulk_db(tmp_path / "old.db", auto_vacuum=0)
    engine.dispose()
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", url)
    _register()
    dry = CliRunner().invoke(app, ["db", "purge", "--dry-run", "--vacuum"])
    assert dry.exit_code == 0 and "switched" not in dry.stdout  # a dry run changes nothing
    real = CliRunner().invoke(app, ["db", "purge", "--vacuum"])
    assert real.exit_code == 0, real.output
    assert real.stdout.startswith("database switched to incremental auto-vacuum")
    with sqlite3.connect(tmp_path / "old.db") as conn:
        assert conn.execute("PRAGMA auto_vacuum").fetchone() == (2,)
        assert conn.execute("PRAGMA freelist_count").fetchone() == (0,)


def test_metrics_scrape_reads_one_index_entry_per_building(tmp_path: Path) -> None:
    """/metrics' version gauge looks up each building's newest version in the
    (building, version) index: no scan of the versions (its cost is flat in the history)."""
    from starlette.testclient import TestClient

    from service.api.app import create_app

    url = f"sqlite:///{tmp_path / 'm.db'}"
    upgrade_engine = make_engine(url)
    upgrade(upgrade_engine)
    upgrade_engine.dispose()
    application = create_app(
        Settings(database_url=url, cycle=CycleSettings(scheduler_enabled=False))
    )
    engine = application.state.engine
    new_building(application.state.sessionmaker, "b2")
    with engine.begin() as conn:
        conn.execute(insert(ParamVersion), [
            {"building_id": "b2", "version": k, "theta_state": THETA, "reason": "x",
             "created_ts": k} for k in range(1, 501)
        ])  # fmt: skip
    with application.state.sessionmaker() as session:
        token = create_key(session, role="operator")[1]  # /metrics needs an operator key
        session.commit()
    statements: list[tuple[str, Any]] = []

    def _capture(_c: Any, _cur: Any, stmt: str, params: Any, _ctx: Any, _many: bool) -> None:
        statements.append((stmt, params))

    event.listen(engine, "before_cursor_execute", _capture)
    try:
        with TestClient(application) as client:
            body = client.get("/metrics", headers=auth(token)).text
        assert 'bldgctl_parameter_versions{building="b2"} 500.0' in body
        event.remove(engine, "before_cursor_execute", _capture)
        plans = []
        with engine.connect() as conn:
            for stmt, params in statements:
                if "param_versions" in stmt:
                    rows = conn.exec_driver_sql(f"EXPLAIN QUERY PLAN {stmt}", params).all()
                    plans.append(" | ".join(str(r[-1]) for r in rows))
        assert plans, statements
        for plan in plans:
            assert "SCAN param_versions" not in plan and "INDEX" in plan, plan
    finally:
        if event.contains(engine, "before_cursor_execute", _capture):
            event.remove(engine, "before_cursor_execute", _capture)
        engine.dispose()
