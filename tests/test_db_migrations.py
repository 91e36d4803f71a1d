"""Migrations: from empty to head, from the previous revision, down and up again, and the
models match the migrated schema; `bldgctl db upgrade` runs them without an alembic.ini."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text
from typer.testing import CliRunner

from service.db.engine import make_engine
from service.db.migrate import current_revision, downgrade, head_revision, upgrade
from service.db.models import Base

TABLES = {
    "buildings",
    "telemetry",
    "telemetry_hourly",
    "forecasts",
    "param_versions",
    "plans",
    "api_keys",
    "audit_log",
    "cycle_runs",
    "holds",
    "away_periods",
    "energy_prices",
}


def test_upgrade_from_empty_creates_every_table_and_matches_the_models(empty_db_url: str) -> None:
    engine = make_engine(empty_db_url)
    try:
        assert current_revision(engine) is None
        upgrade(engine)
        assert current_revision(engine) == head_revision() == "0005"
        assert set(inspect(engine).get_table_names()) >= TABLES
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(ctx, Base.metadata) == []
        upgrade(engine)  # idempotent at head
        assert current_revision(engine) == "0005"
    finally:
        engine.dispose()


def test_upgrade_from_previous_revision_keeps_data_and_downgrade_round_trips(
    empty_db_url: str,
) -> None:
    engine = make_engine(empty_db_url)
    try:
        upgrade(engine, "0001")
        with engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO buildings (id, name, timezone, p_hp_max_kw, p_bh_max_kw,"
                    " comfort_schedule_c, calibration_mode, w_c, w_e, w_d, created_ts,"
                    " updated_ts) VALUES ('b1', 'B', 'UTC', 3, 6, '[21]', 'online', 0.2,"
                    " 0.15, 0.8, 0, 0)"
                )
            )
            conn.execute(
                text(
                    "INSERT INTO telemetry (building_id, ts, t_in_c, t_out_c, q_sol_wm2,"
                    " p_hp_kw, p_bh_kw, defrost, received_ts)"
                    " VALUES ('b1', 3600, 20.5, 1.0, 0, 1.2, 0, false, 0)"
                )
            )
        upgrade(engine)
        with engine.connect() as conn:
            row = conn.execute(
                text("SELECT calibration_needed, learned_until_ts FROM buildings")
            ).one()
            assert (bool(row[0]), row[1]) == (False, None)
            floor = conn.execute(text("SELECT min_indoor_c FROM buildings")).scalar_one()
            assert floor == 16.0  # existing buildings get the default comfort floor
            assert conn.execute(text("SELECT t_in_c FROM telemetry")).scalar_one() == 20.5

        downgrade(engine, "0001")
        columns = {c["name"] for c in inspect(engine).get_columns("buildings")}
        assert "calibration_needed" not in columns
        with engine.connect() as conn:
            # The batch copy of `buildings` must not cascade-delete the telemetry.
            assert conn.execute(text("SELECT count(*) FROM telemetry")).scalar_one() == 1
        upgrade(engine)
        downgrade(engine, "base")
        assert not TABLES & set(inspect(engine).get_table_names())
        upgrade(engine)
        assert current_revision(engine) == "0005"
    finally:
        engine.dispose()


def test_cli_db_upgrade_in_a_fresh_directory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.cli.main import _register, app

    _register()
    monkeypatch.chdir(tmp_path)  # no alembic.ini here
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", "sqlite:///./fresh.db")
    result = CliRunner().invoke(app, ["db", "upgrade"])
    assert result.exit_code == 0, result.output
    assert "0005" in result.output
    engine = make_engine(f"sqlite:///{tmp_path / 'fresh.db'}")
    assert current_revision(engine) == "0005"
    engine.dispose()


def test_cli_db_upgrade_bad_url_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    from service.cli.main import _register, app

    _register()
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", "nosuchdb://x")
    result = CliRunner().invoke(app, ["db", "upgrade"])
    assert result.exit_code != 0
    assert len(result.output.strip().splitlines()) == 1
    assert result.output.startswith("error:")
