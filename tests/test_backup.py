"""`bldgctl db backup` under concurrent ingest, `bldgctl db restore` and its refusals, and
the copy `serve` makes before a migration."""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import create_engine, insert, text
from sqlalchemy.engine import make_url
from starlette.testclient import TestClient
from typer.testing import CliRunner

from controller.units import HOUR_S as H
from service.api.app import create_app
from service.cli.main import _register, app
from service.core.settings import CycleSettings, Settings
from service.db.backup import BackupError, backup_before_migration, daemon_lock, inspect_file
from service.db.engine import make_engine
from service.db.migrate import head_revision, upgrade
from service.db.models import Telemetry
from service.repo.keys import create_key
from tests.helpers.api import BUILDING, auth
from tests.helpers.database import postgres_url_or_skip

T0 = (int(time.time()) // H - 24 * 20) * H  # twenty days ago
URL = "/v1/buildings/house-1/telemetry"


def _iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat()


def _sample(k: int) -> dict[str, Any]:
    return {"ts": _iso(T0 + 300 * k), "t_in_c": 20.0 + (k % 50) / 10, "t_out_c": 2.0,
            "q_sol_wm2": float(k % 700), "p_hp_kw": 1.5, "p_bh_kw": 0.0}  # fmt: skip


def _cli(*args: str) -> Any:
    _register()
    return CliRunner().invoke(app, list(args))


class Ingest(threading.Thread):
    """A gateway posting batches of samples until stopped; ``acked`` holds (time of the
    2xx, sample index) for every acknowledged sample."""

    def __init__(self, client: TestClient, headers: dict[str, str]) -> None:
        super().__init__(daemon=True)
        self.client, self.headers = client, headers
        self.stop = threading.Event()
        self.acked: list[tuple[float, int]] = []
        self.errors: list[str] = []

    def run(self) -> None:
        k = 0
        while not self.stop.is_set() and k < 20 * 288 - 6:
            batch = list(range(k, k + 6))
            r = self.client.post(URL, json={"samples": [_sample(i) for i in batch]},
                                 headers=self.headers)  # fmt: skip
            if r.status_code != 200 or r.json()["accepted"] != len(batch):
                self.errors.append(f"{r.status_code} {r.text[:200]}")
                return
            now = time.monotonic()
            self.acked.extend((now, i) for i in batch)
            k += 6


@pytest.fixture
def served(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[TestClient, str]]:
    url = f"sqlite:///{tmp_path / 'live.db'}"
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", url)
    application = create_app(
        Settings(database_url=url, cycle=CycleSettings(scheduler_enabled=False))
    )
    engine = application.state.engine
    upgrade(engine)
    with TestClient(application) as client:
        with application.state.sessionmaker() as s:
            _, op = create_key(s, role="operator")
            s.commit()
        assert client.post("/v1/buildings", json=BUILDING, headers=auth(op)).status_code == 201
        client.post("/v1/buildings", json={**BUILDING, "id": "bulk"}, headers=auth(op))
        with engine.begin() as conn:  # a bigger file, so that the copy takes a while
            conn.execute(insert(Telemetry), [
                {"building_id": "bulk", "ts": T0 - 300 * k, "t_in_c": 20.0, "t_out_c": 5.0,
                 "q_sol_wm2": 0.0, "p_hp_kw": 1.0, "p_bh_kw": 0.0, "defrost": False,
                 "received_ts": 0} for k in range(1, 150_001)
            ])  # fmt: skip
        with application.state.sessionmaker() as s:
            _, gw = create_key(s, role="gateway", building_id="house-1")
            s.commit()
        yield client, gw
    engine.dispose()


def test_backup_under_concurrent_ingest_restores_every_acknowledged_sample(
    served: tuple[TestClient, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    client, gw = served
    ingest = Ingest(client, auth(gw))
    ingest.start()
    while len(ingest.acked) < 300 and ingest.is_alive():
        time.sleep(0.01)
    began = time.monotonic()
    copy = tmp_path / "copy.db"
    result = _cli("db", "backup", str(copy))
    ended = time.monotonic()
    time.sleep(0.3)
    ingest.stop.set()
    ingest.join(30)
    assert not ingest.errors, ingest.errors
    assert result.exit_code == 0, result.output
    assert "integrity ok" in result.stdout
    before = {i for t, i in ingest.acked if t <= began}
    during = [i for t, i in ingest.acked if began < t <= ended]
    assert len(before) >= 300 and max(i for _, i in ingest.acked) > max(before)
    print(f"\nbackup took {ended - began:.2f} s; {len(during)} samples acknowledged meanwhile")

    # Restore into a fresh place (the daemon's own file stays in use by the client).
    target = tmp_path / "restored.db"
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", f"sqlite:///{target}")
    restored = _cli("db", "restore", str(copy))
    assert restored.exit_code == 0, restored.output
    with sqlite3.connect(target) as conn:
        assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        rows = conn.execute(
            "SELECT ts, t_in_c, q_sol_wm2 FROM telemetry WHERE building_id = 'house-1'"
        ).fetchall()
        assert (
            conn.execute("SELECT count(*) FROM telemetry WHERE building_id = 'bulk'").fetchone()[0]
            == 150_000
        )
    got = {int(ts): (t_in, q) for ts, t_in, q in rows}
    for i in before:
        s = _sample(i)
        assert got.get(T0 + 300 * i) == (s["t_in_c"], s["q_sol_wm2"]), i
    # Every row of the copy is one that was acknowledged (by the end): nothing half-written.
    acked_ts = {T0 + 300 * i for _, i in ingest.acked}
    assert set(got) <= acked_ts


def test_backup_refusals(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    url = f"sqlite:///{tmp_path / 'b.db'}"
    engine = make_engine(url)
    upgrade(engine)
    engine.dispose()
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", url)
    (tmp_path / "taken.db").write_text("x")
    r = _cli("db", "backup", str(tmp_path / "taken.db"))
    assert r.exit_code == 1 and "already exists" in r.output
    r = _cli("db", "backup", str(tmp_path / "no" / "such" / "dir.db"))
    assert r.exit_code == 1 and "does not exist" in r.output
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", "postgresql+psycopg://u@127.0.0.1:1/db")
    r = _cli("db", "backup", str(tmp_path / "pg.db"))
    assert r.exit_code == 1 and "pg_dump --format=custom" in r.output
    assert len(r.output.strip().splitlines()) == 1


def _migrated(path: Path, revision: str = "head") -> Path:
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine, revision)
    engine.dispose()
    return path


def test_restore_refusals(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    target = _migrated(tmp_path / "live.db")
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", f"sqlite:///{target}")
    junk = tmp_path / "junk.db"
    junk.write_bytes(os.urandom(4096))
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as conn:
        conn.execute("CREATE TABLE notes (x TEXT)")
    newer = tmp_path / "newer.db"
    shutil.copyfile(_migrated(tmp_path / "n.db"), newer)
    with sqlite3.connect(newer) as conn:
        conn.execute("UPDATE alembic_version SET version_num = 'zz99_from_the_future'")
    cases = [
        (junk, "not a SQLite database"),
        (other, "not a bldgctl database"),
        (newer, "from a newer schema (revision 'zz99_from_the_future'"),
        (tmp_path / "missing.db", "does not exist"),
        (target, "is the database itself"),
    ]
    stamp = target.stat().st_mtime_ns
    for source, message in cases:
        r = _cli("db", "restore", str(source))
        assert r.exit_code == 1 and message in r.output, (source, r.output)
        assert len(r.output.strip().splitlines()) == 1
    good = _migrated(tmp_path / "good.db")
    with daemon_lock(f"sqlite:///{target}"):  # a `serve` runs on it
        r = _cli("db", "restore", str(good))
        assert r.exit_code == 1 and "a bldgctl daemon runs on" in r.output
    from service.cycle.scheduling.leader import single_scheduler

    with single_scheduler(f"sqlite:///{target}"):  # a worker runs on it
        r = _cli("db", "restore", str(good))
        assert r.exit_code == 1 and "stop it first" in r.output
    assert target.stat().st_mtime_ns == stamp  # refusals never touched it
    assert list(tmp_path.glob("live.db.before-restore-*")) == []
    # An older schema is accepted (the next serve migrates it); the old file is kept.
    old = _migrated(tmp_path / "old.db", "0003")
    r = _cli("db", "restore", str(old))
    assert r.exit_code == 0, r.output
    assert inspect_file(target)[0] == "0003"
    assert len(list(tmp_path.glob("live.db.before-restore-*"))) == 1
    with pytest.raises(BackupError, match="not a SQLite database"):
        inspect_file(junk)


def test_serve_backs_the_file_up_before_a_migration(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from service.cli.serve import _prepare_database

    path = _migrated(tmp_path / "s.db", "0003")
    url = f"sqlite:///{path}"
    with sqlite3.connect(path) as conn:
        conn.execute(
            "INSERT INTO buildings (id, name, timezone, p_hp_max_kw, p_bh_max_kw, "
            "comfort_schedule_c, calibration_mode, w_c, w_e, w_d, created_ts, updated_ts, "
            "calibration_needed, online_rejections) VALUES ('b', 'b', 'UTC', 3, 6, '[]', "
            "'online', 1, 1, 1, 0, 0, 0, 0)"
        )
    _prepare_database(Settings(database_url=url))
    (copy,) = tmp_path.glob("s.db.0003-*.bak")
    assert inspect_file(copy)[0] == "0003" and inspect_file(path)[0] == head_revision()
    with sqlite3.connect(copy) as conn:
        assert conn.execute("SELECT id FROM buildings").fetchall() == [("b",)]
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA auto_vacuum").fetchone() == (2,)
    _prepare_database(Settings(database_url=url))  # at head: no second copy
    assert len(list(tmp_path.glob("s.db.*.bak"))) == 1
    assert backup_before_migration(url, head_revision()) is None
    assert backup_before_migration(f"sqlite:///{tmp_path / 'new.db'}", "x") is None


@pytest.mark.postgres
def test_pg_dump_under_concurrent_ingest_restores_every_acknowledged_sample(
    tmp_path: Path,
) -> None:
    """The documented PostgreSQL procedure (docs/reliability.md): pg_dump while a gateway
    ingests, pg_restore into an empty database."""
    base = postgres_url_or_skip()
    if shutil.which("pg_dump") is None or shutil.which("pg_restore") is None:
        pytest.skip("pg_dump/pg_restore are not installed")
    from tests.helpers.database import create_pg_schema, drop_pg_schema

    schema, url = create_pg_schema(base)
    name = f"bldgctl_restore_{os.getpid()}"
    admin = create_engine(base, isolation_level="AUTOCOMMIT")
    try:
        application = create_app(
            Settings(database_url=url, cycle=CycleSettings(scheduler_enabled=False))
        )
        upgrade(application.state.engine)
        with TestClient(application) as client:
            with application.state.sessionmaker() as s:
                _, op = create_key(s, role="operator")
                s.commit()
            assert client.post("/v1/buildings", json=BUILDING, headers=auth(op)).status_code == 201
            with application.state.sessionmaker() as s:
                _, gw = create_key(s, role="gateway", building_id="house-1")
                s.commit()
            ingest = Ingest(client, auth(gw))
            ingest.start()
            while len(ingest.acked) < 120 and ingest.is_alive():
                time.sleep(0.01)
            began = time.monotonic()
            dump = tmp_path / "bldgctl.dump"
            libpq = make_url(base).set(drivername="postgresql").render_as_string(False)
            subprocess.run(["pg_dump", "--format=custom", "--schema", schema, "--file",
                            str(dump), libpq], check=True, timeout=120)  # fmt: skip
            time.sleep(0.3)
            ingest.stop.set()
            ingest.join(30)
        application.state.engine.dispose()
        assert not ingest.errors, ingest.errors
        before = {i for t, i in ingest.acked if t <= began}
        with admin.connect() as conn:
            conn.execute(text(f'CREATE DATABASE "{name}"'))
        restored = make_url(libpq).set(database=name).render_as_string(False)
        subprocess.run(["pg_restore", "--no-owner", "--dbname", restored, str(dump)],
                       check=True, timeout=120)  # fmt: skip
        check = create_engine(make_url(base).set(database=name))
        with check.connect() as conn:
            rows = conn.execute(text(
                f'SELECT ts, t_in_c FROM "{schema}".telemetry WHERE building_id = \'house-1\''
            )).all()  # fmt: skip
        check.dispose()
        got = {int(ts): t for ts, t in rows}
        for i in before:
            assert got.get(T0 + 300 * i) == _sample(i)["t_in_c"], i
        assert set(got) <= {T0 + 300 * i for _, i in ingest.acked}
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        admin.dispose()
        drop_pg_schema(base, schema)


def test_purge_under_concurrent_ingest(served: tuple[TestClient, str]) -> None:
    """The daemon's purge deletes in short transactions: ingest goes on meanwhile, no
    request fails, and no acknowledged sample is touched."""
    from service.retention import cutoff_ts, purge

    client, gw = served
    url = os.environ["BLDGCTL_DATABASE_URL"]
    ingest = Ingest(client, auth(gw))
    ingest.start()
    while len(ingest.acked) < 60 and ingest.is_alive():
        time.sleep(0.01)
    now = int(time.time())
    engine = make_engine(url)
    try:
        report = purge(engine, Settings(database_url=url), now_ts=now)
    finally:
        engine.dispose()
    ingest.stop.set()
    ingest.join(30)
    assert not ingest.errors, ingest.errors
    cut = cutoff_ts(now, Settings().retention.telemetry_days)
    assert cut is not None
    expected = sum(1 for k in range(1, 150_001) if T0 - 300 * k < cut)
    assert report.deleted["telemetry"] == expected > 20_000  # several chunks
    with sqlite3.connect(url.removeprefix("sqlite:///")) as conn:
        got = {int(r[0]) for r in conn.execute(
            "SELECT ts FROM telemetry WHERE building_id = 'house-1'"
        )}  # fmt: skip
        assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
    assert {T0 + 300 * i for _, i in ingest.acked} <= got
