"""Replicas: one scheduler per SQLite file, advisory-lock leadership on PostgreSQL, and two
real `bldgctl worker` processes sharing hours (one killed mid-hour with SIGKILL)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from controller.units import HOUR_S
from service.cli.main import _register, app
from service.core.timeutil import iso
from service.cycle.scheduling.leader import (
    LOCK_NAMESPACE,
    SchedulerFileLock,
    SchedulerLockedError,
    lead,
    lock_key,
    lock_namespace,
    shard_of,
)
from service.db.engine import make_engine
from service.db.models import CycleRun, ParamVersion
from service.db.session import make_sessionmaker
from tests.helpers.database import create_pg_schema, drop_pg_schema, postgres_url_or_skip

_register()


def test_a_second_scheduler_on_one_sqlite_file_is_refused(tmp_path: Path) -> None:
    db = tmp_path / "fleet.db"
    first = SchedulerFileLock(db)
    first.acquire()
    try:
        with pytest.raises(SchedulerLockedError, match="another scheduler already runs"):
            SchedulerFileLock(db).acquire()
        env = {"BLDGCTL_DATABASE_URL": f"sqlite:///{db}"}
        for args in (["serve", "--port", "18999"], ["worker"]):
            result = CliRunner().invoke(app, args, env=env)
            assert result.exit_code == 1, result.output
            assert "another scheduler already runs" in result.output
            assert f"pid {os.getpid()}" in result.output
    finally:
        first.release()
    again = SchedulerFileLock(db)  # released: the next scheduler may start
    again.acquire()
    again.release()


def test_shards_and_lock_keys_are_stable() -> None:
    assert shard_of("house-1", 8) == shard_of("house-1", 8)
    assert {shard_of(f"b{k}", 4) for k in range(100)} == {0, 1, 2, 3}
    assert shard_of("x", 1) == 0
    keys = {lock_key(h * 3600, s, 4) for h in range(10) for s in range(4)}
    assert len(keys) == 40 and all(0 <= k < 2**31 for k in keys)


@pytest.mark.postgres
@pytest.mark.parametrize("db_url", ["postgres"], indirect=True)
def test_only_one_replica_leads_an_hour_shard(db_url: str) -> None:
    a, b = make_engine(db_url), make_engine(db_url)
    try:
        with lead(a, 7200, 0, 2) as first:
            assert first
            with lead(b, 7200, 0, 2) as second, lead(b, 7200, 1, 2) as other_shard:
                assert not second and other_shard
        with lead(b, 7200, 0, 2) as after:
            assert after  # the lock went with the leader's transaction
    finally:
        a.dispose()
        b.dispose()


@pytest.mark.postgres
@pytest.mark.parametrize("db_url", ["postgres"], indirect=True)
def test_deployments_in_two_schemas_do_not_share_leadership(db_url: str) -> None:
    # Advisory locks belong to the database: without the schema in the key, a staging
    # deployment beside production (or a concurrent test run) would take its hours.
    schema, other_url = create_pg_schema(postgres_url_or_skip())
    a, b = make_engine(db_url), make_engine(other_url)
    try:
        with lead(a, 7200) as here, lead(b, 7200) as there:
            assert here and there
    finally:
        a.dispose()
        b.dispose()
        drop_pg_schema(postgres_url_or_skip(), schema)
    assert lock_namespace("public") == LOCK_NAMESPACE
    spaces = {lock_namespace(f"s{k}") for k in range(100)}
    assert len(spaces) == 100 and all(0 <= n < 2**31 for n in spaces)


def _worker(url: str, start: int, end: int, log: Path) -> subprocess.Popen[bytes]:
    from tests.helpers.cycle import FAST

    env = {
        **os.environ,
        "BLDGCTL_DATABASE_URL": url,
        "BLDGCTL_CYCLE_BATCH_SIZE": "1",  # every building-hour commits on its own
        "BLDGCTL_LOG_LEVEL": "info",
        **{f"BLDGCTL_{k.upper()}": str(v) for k, v in FAST.items()},
    }
    entry = "from service.cli.main import main; main()"
    cmd = [sys.executable, "-c", entry, "worker", "--from", iso(start), "--to", iso(end)]
    with log.open("wb") as out:  # the child keeps its own descriptor
        return subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT)


@pytest.mark.postgres
@pytest.mark.slow
@pytest.mark.parametrize("db_url", ["postgres"], indirect=True)
def test_two_workers_run_each_building_hour_once_even_when_one_dies(
    db_url: str, tmp_path: Path
) -> None:
    from tests.helpers.cycle import FIT_H, new_building, thermostat_samples

    engine = make_engine(db_url)
    factory = make_sessionmaker(engine)
    buildings = [f"b{k}" for k in range(4)]
    for b in buildings:
        new_building(factory, b, thermostat_samples(5))
    hours = [FIT_H + k * HOUR_S for k in range(4)]  # the first: four first fits, ~1 s each
    logs = [tmp_path / "a.log", tmp_path / "b.log"]
    procs = [_worker(db_url, hours[0], hours[-1] + HOUR_S, log) for log in logs]

    def runs(hour: int) -> int:
        with factory() as s:
            stmt = select(func.count()).select_from(CycleRun).where(CycleRun.hour_ts == hour)
            return int(s.scalar(stmt) or 0)

    try:
        leading = f"cycle for {iso(hours[0])}"
        deadline = time.monotonic() + 60
        leader = None
        while leader is None or runs(hours[0]) < 1:
            assert time.monotonic() < deadline, [log.read_text() for log in logs]
            assert all(p.poll() is None for p in procs), [log.read_text() for log in logs]
            if leader is None:
                found = [i for i, log in enumerate(logs) if leading in log.read_text()]
                leader = found[0] if found else None
            time.sleep(0.05)
        killed_after = runs(hours[0])
        assert killed_after < len(buildings), "the hour finished before the kill"
        procs[leader].send_signal(signal.SIGKILL)  # mid-hour, lock held
        other = procs[1 - leader]
        assert other.wait(120) == 0, logs[1 - leader].read_text()
        procs[leader].wait(10)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
    with factory() as s:
        rows = s.execute(select(CycleRun.building_id, CycleRun.hour_ts)).all()
        fits = s.execute(
            select(ParamVersion.building_id, func.count())
            .where(ParamVersion.reason == "initial-fit")
            .group_by(ParamVersion.building_id)
        ).all()
    engine.dispose()
    assert sorted((str(b), int(h)) for b, h in rows) == sorted(
        (b, h) for b in buildings for h in hours
    )
    assert dict(fits) == dict.fromkeys(buildings, 1)  # no hour was computed twice
    ran: list[str] = []
    for log in logs:
        ran += [
            line.split("ran ", 1)[1] for line in log.read_text().splitlines() if " ran " in line
        ]
    assert len(ran) == len(set(ran))  # no (building, hour) logged by both workers
    # The survivor finished the killed leader's hour: everything after the kill.
    survivor = logs[1 - leader].read_text()
    assert f"{iso(hours[0])} done" in survivor


def test_worker_check_reads_the_heartbeat(tmp_path: Path) -> None:
    beat = tmp_path / "beat"
    args = ["worker", "--check", "--heartbeat-file", str(beat), "--heartbeat-s", "10"]
    assert CliRunner().invoke(app, args).exit_code == 1  # no heartbeat yet
    beat.write_text(f"{time.time() - 5:.0f}\n")
    ok = CliRunner().invoke(app, args)
    assert ok.exit_code == 0 and "healthy" in ok.output
    beat.write_text(f"{time.time() - 31:.0f}\n")  # three periods missed
    assert CliRunner().invoke(app, args).exit_code == 1
