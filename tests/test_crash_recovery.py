"""Crash under load: ``bldgctl serve`` killed with SIGKILL while gateways stream telemetry
and an operator runs cycles; restarted each time on the same SQLite file.

Gateway threads (one per building, and a second one for building ``b0`` posting the
other half of its 5-minute slots, as a restarted gateway flushing its buffer would)
post batches of samples, resend some (as after a lost answer) and retry every batch
until it is answered 2xx. An operator thread posts ``/cycle`` for random buildings. The
server is killed ``KILLS`` times at seeded random moments, one of them while a cycle
computes, and restarted. Afterwards:

* every sample acknowledged with a 2xx is stored exactly once, with its values;
* the hourly rows equal a resampling of the raw rows; every plan has its run record and
  24 finite steps; parameter versions are contiguous and no hour was learned twice;
* ``PRAGMA integrity_check`` is ``ok`` and no foreign key dangles;
* the scheduler (``bldgctl serve``'s own) has caught up every hour of its window;
* ``/action`` answered within ``MAX_RESTART_S`` of each restart.

Only 127.0.0.1 is used. The figures are printed (``-s``) for docs/reliability.md.
"""

from __future__ import annotations

import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from contextlib import suppress
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from numpy.testing import assert_allclose
from sqlalchemy import text

from controller.resample import CHANNELS, resample_hourly
from controller.units import HOUR_S
from service.db.engine import make_engine
from service.db.migrate import upgrade
from service.db.session import make_sessionmaker
from service.repo.buildings import create_building
from service.repo.keys import create_key
from service.repo.params import add_param_version

SEED = 20240917
KILLS = 4
MAX_RESTART_S = 10.0
HISTORY_H = 30
CATCH_UP_H = 3
BUILDINGS = ("b0", "b1", "b2")
BLDGCTL = "from service.cli.main import main; main()"
THETA = {"C": 6.0, "R_m": 1.5, "R_out": 6.0, "T_m": 20.0, "eta": 0.95, "alpha": 3.0}
COST = {"O": 1.0, "R1": 0.05, "R2": 0.5}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


Row = tuple[int, float, float, float, float, float]


def make_samples(rng: random.Random, start: int, end: int) -> list[Row]:
    """Plausible 5-minute samples in [start, end): a slow indoor drift, cold outside."""
    out: list[Row] = []
    for ts in range(start, end, 300):
        hour = (ts % 86400) / HOUR_S
        t_in = round(20.0 + 0.8 * math.sin(hour / 24 * 2 * math.pi) + rng.gauss(0, 0.05), 3)
        t_out = round(2.0 + 4.0 * math.sin((hour - 9) / 24 * 2 * math.pi), 3)
        q = round(max(0.0, 400.0 * math.sin((hour - 6) / 12 * math.pi)), 1)
        p_hp = round(rng.uniform(0.3, 2.5), 3)
        out.append((ts, t_in, t_out, q, p_hp, 0.0))
    return out


@dataclass
class Stats:
    requests: int = 0
    transport_errors: int = 0
    server_errors: int = 0
    cycles_ok: int = 0
    lock = threading.Lock()

    def add(self, **counts: int) -> None:
        with self.lock:
            for name, n in counts.items():
                setattr(self, name, getattr(self, name) + n)


@dataclass(eq=False)  # threads must stay hashable
class Gateway(threading.Thread):
    base: str
    token: str
    building: str
    samples: list[Row]
    rng: random.Random
    stats: Stats
    deadline: float
    acked: dict[int, Row] = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__init__(daemon=True)

    def _post(self, http: httpx.Client, batch: list[Row]) -> None:
        body = {"samples": [dict(zip(("ts", *CHANNELS), (_iso(r[0]), *r[1:]), strict=True))
                            for r in batch]}  # fmt: skip
        url = f"{self.base}/v1/buildings/{self.building}/telemetry"
        while time.monotonic() < self.deadline:
            self.stats.add(requests=1)
            try:
                response = http.post(
                    url, json=body, headers={"Authorization": f"Bearer {self.token}"}
                )
            except httpx.TransportError:
                self.stats.add(transport_errors=1)
                time.sleep(0.1)
                continue
            if response.status_code >= 500:
                self.stats.add(server_errors=1)
                time.sleep(0.1)
                continue
            assert response.status_code == 200, response.text
            answer = response.json()
            assert answer["rejected"] == 0, answer  # every sample here is good
            for row in batch:  # accepted or an identical duplicate: acknowledged
                self.acked[row[0]] = row
            return
        raise AssertionError(f"{self.building}: a batch was never acknowledged")

    def _forecast(self, http: httpx.Client) -> None:
        """The next day's weather, until it is stored."""
        first = self.samples[-1][0] // HOUR_S * HOUR_S
        hours = [
            {"ts": _iso(first + k * HOUR_S), "t_out_c": 1.0, "q_sol_wm2": 0.0} for k in range(26)
        ]
        url = f"{self.base}/v1/buildings/{self.building}/forecast"
        while time.monotonic() < self.deadline:
            self.stats.add(requests=1)
            try:
                r = http.post(
                    url, json={"hours": hours}, headers={"Authorization": f"Bearer {self.token}"}
                )
            except httpx.TransportError:
                self.stats.add(transport_errors=1)
                time.sleep(0.1)
                continue
            if r.status_code < 500:
                assert r.status_code == 200, r.text
                return
            self.stats.add(server_errors=1)

    def run(self) -> None:
        # As a gateway back from an outage: the newest half hour first (the cycles plan
        # from it), then the history, oldest first.
        since = self.samples[-1][0] // HOUR_S * HOUR_S - 1800
        recent = [r for r in self.samples if r[0] >= since]
        order = recent + [r for r in self.samples if r[0] < since]
        with httpx.Client(timeout=5.0) as http:
            self._forecast(http)
            i = 0
            while i < len(order):
                batch = order[i : i + self.rng.randint(1, 24)]
                self._post(http, batch)
                if self.rng.random() < 0.15:  # the answer "was lost": send it again
                    self._post(http, batch)
                i += len(batch)
                time.sleep(self.rng.uniform(0.0, 0.02))


class Operator(threading.Thread):
    def __init__(self, base: str, token: str, rng: random.Random, stats: Stats) -> None:
        super().__init__(daemon=True)
        self.base, self.token, self.rng, self.stats = base, token, rng, stats
        self.stop = threading.Event()
        self.in_flight = threading.Event()

    def run(self) -> None:
        with httpx.Client(timeout=30.0) as http:
            while not self.stop.is_set():
                bid = self.rng.choice(BUILDINGS)
                self.stats.add(requests=1)
                self.in_flight.set()
                try:
                    r = http.post(f"{self.base}/v1/buildings/{bid}/cycle",
                                  headers={"Authorization": f"Bearer {self.token}"})  # fmt: skip
                    if r.status_code >= 500:
                        self.stats.add(server_errors=1)
                    else:
                        assert r.status_code == 200, r.text
                        self.stats.add(cycles_ok=1)
                except httpx.TransportError:
                    self.stats.add(transport_errors=1)
                finally:
                    self.in_flight.clear()
                self.stop.wait(self.rng.uniform(0.1, 0.4))


class Server:
    def __init__(self, tmp: Path, db: Path, gateway_token: str) -> None:
        self.port = _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = tmp / "server.log"
        self.gateway_token = gateway_token
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("BLDGCTL_")}
        self.env.update(
            BLDGCTL_DATABASE_URL=f"sqlite:///{db}", BLDGCTL_LOG_LEVEL="warning",
            BLDGCTL_CYCLE_CATCH_UP_HOURS=str(CATCH_UP_H), BLDGCTL_CYCLE_HISTORY_DAYS="3",
        )  # fmt: skip
        self.proc: subprocess.Popen[bytes] | None = None
        self.cwd = tmp

    def start(self, *, scheduler: bool = True) -> float:
        """Start and wait for ``/action`` to answer; the seconds that took."""
        t0 = time.monotonic()
        env = {**self.env, "BLDGCTL_CYCLE_SCHEDULER_ENABLED": str(scheduler).lower()}
        with self.log.open("ab") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-c", BLDGCTL, "serve", "--host", "127.0.0.1",
                 "--port", str(self.port)],
                cwd=self.cwd, env=env, stdout=log, stderr=subprocess.STDOUT,
            )  # fmt: skip
        headers = {"Authorization": f"Bearer {self.gateway_token}"}
        while True:
            assert self.proc.poll() is None, self.log.read_text()[-3000:]
            # Refused connections mean the server is still starting: poll again.
            with suppress(httpx.TransportError):
                r = httpx.get(f"{self.base}/v1/buildings/b0/action", headers=headers, timeout=1)
                if r.status_code == 200:
                    return time.monotonic() - t0
            assert time.monotonic() - t0 < 60, "the server did not come up"
            time.sleep(0.05)

    def kill9(self) -> None:
        assert self.proc is not None and self.proc.poll() is None
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def prepare(db: Path, learned_until_ts: int) -> dict[str, str]:
    """Buildings whose first fit is done (learned up to ``learned_until_ts``), and keys."""
    engine = make_engine(f"sqlite:///{db}")
    upgrade(engine)
    tokens: dict[str, str] = {}
    with make_sessionmaker(engine)() as s:
        for bid in BUILDINGS:
            b = create_building(s, building_id=bid, name=bid, timezone="Europe/Berlin",
                                p_hp_max_kw=3.0, p_bh_max_kw=6.0)  # fmt: skip
            v = add_param_version(s, building_id=bid, theta_state=THETA, theta_cost=COST,
                                  reason="initial-fit")  # fmt: skip
            v.learned_until_ts = b.learned_until_ts = learned_until_ts
            b.calibration_needed = False
            tokens[bid] = create_key(s, role="gateway", building_id=bid)[1]
        tokens["b0-second"] = create_key(s, role="gateway", building_id="b0")[1]
        tokens["operator"] = create_key(s, role="operator")[1]
        s.commit()
    engine.dispose()
    return tokens


def check_database(db: Path, acked: dict[str, dict[int, Row]], window: list[int]) -> dict[str, int]:
    engine = make_engine(f"sqlite:///{db}")
    try:
        with engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA integrity_check").scalar() == "ok"
            assert conn.exec_driver_sql("PRAGMA foreign_key_check").all() == []
            stored_total = 0
            for bid in BUILDINGS:
                rows = conn.execute(
                    text("SELECT ts, t_in_c, t_out_c, q_sol_wm2, p_hp_kw, p_bh_kw FROM telemetry "
                         "WHERE building_id = :b ORDER BY ts"), {"b": bid},
                ).all()  # fmt: skip
                stored = {int(r[0]): tuple(r) for r in rows}
                assert len(stored) == len(rows)  # one row per (building, ts)
                stored_total += len(rows)
                lost = sorted(set(acked[bid]) - set(stored))
                assert not lost, f"{bid}: {len(lost)} acknowledged samples lost, first {lost[:3]}"
                for ts, row in acked[bid].items():
                    assert stored[ts] == row, (bid, ts, stored[ts], row)
                _check_hourly(conn, bid, rows)
                _check_plans_and_versions(conn, bid)
                done = {
                    int(h)
                    for (h,) in conn.execute(
                        text("SELECT hour_ts FROM cycle_runs WHERE building_id = :b"), {"b": bid}
                    )
                }
                missing = [h for h in window if h not in done]
                assert not missing, f"{bid}: hours never run: {[_iso(h) for h in missing]}"
            plans = conn.exec_driver_sql("SELECT count(*) FROM plans").scalar()
            mpc = conn.exec_driver_sql("SELECT count(*) FROM plans WHERE source = 'mpc'").scalar()
            versions = conn.exec_driver_sql("SELECT count(*) FROM param_versions").scalar()
    finally:
        engine.dispose()
    return {
        "stored_samples": stored_total,
        "plans": int(plans or 0),
        "mpc_plans": int(mpc or 0),
        "versions": int(versions or 0),
    }


def _check_hourly(conn: Any, bid: str, rows: Sequence[Any]) -> None:
    """The stored hourly rows are exactly a resampling of the stored raw rows."""
    arr = np.array([r[:6] for r in rows], dtype=np.float64)
    expect = resample_hourly(arr[:, 0].astype(np.int64), arr[:, 1:6])
    stored = conn.execute(
        text("SELECT hour_ts, t_in_c, t_out_c, q_sol_wm2, p_hp_kw, p_bh_kw, coverage, n_samples,"
             " missing FROM telemetry_hourly WHERE building_id = :b ORDER BY hour_ts"), {"b": bid},
    ).all()  # fmt: skip
    by_hour = {int(r[0]): r for r in stored}
    for i, hour in enumerate(expect.hour_ts.tolist()):
        if expect.n_samples[i] == 0:
            assert hour not in by_hour or by_hour[hour][7] == 0
            continue
        row = by_hour.get(hour)
        assert row is not None, f"{bid}: no hourly row for {_iso(hour)}"
        assert int(row[7]) == int(expect.n_samples[i]), (bid, _iso(hour), row[7])
        assert_allclose(row[6], expect.coverage[i])
        assert bool(row[8]) == bool(expect.missing[i])
        if not expect.missing[i]:
            assert_allclose([float(v) for v in row[1:6]], expect.values[i], rtol=1e-12)


def _check_plans_and_versions(conn: Any, bid: str) -> None:
    plans = conn.execute(
        text("SELECT p.hour_ts, p.source, p.steps, r.source FROM plans p LEFT JOIN cycle_runs r"
             " ON r.building_id = p.building_id AND r.hour_ts = p.hour_ts"
             " WHERE p.building_id = :b"), {"b": bid},
    ).all()  # fmt: skip
    for hour, source, steps, run_source in plans:
        assert run_source == source, f"{bid} {_iso(hour)}: plan without its run record"
        steps = json.loads(steps) if isinstance(steps, str) else steps
        assert len(steps) == 24 and all(math.isfinite(s["t_in_c"]) for s in steps)
    versions = conn.execute(
        text("SELECT version, learned_until_ts, reason FROM param_versions"
             " WHERE building_id = :b ORDER BY version"), {"b": bid},
    ).all()  # fmt: skip
    assert [v[0] for v in versions] == list(range(1, len(versions) + 1))
    learned = [v[1] for v in versions if v[1] is not None]
    assert len(learned) == len(set(learned)), f"{bid}: an hour was learned twice: {versions}"
    # Each learning version learned from later data than the one before it.
    assert learned == sorted(learned)
    # Every version after the operator's came from one cycle's one hour: however often
    # an hour's cycle ran (operator, scheduler, restarts), it learned at most once.
    hours = conn.execute(
        text("SELECT count(*) FROM cycle_runs WHERE building_id = :b"), {"b": bid}
    ).scalar()
    assert len(versions) - 1 <= int(hours or 0), f"{bid}: {len(versions)} versions: {versions}"


@pytest.mark.slow
def test_kill_9_under_load_loses_no_acknowledged_sample(tmp_path: Path) -> None:
    rng = random.Random(SEED)
    db = tmp_path / "crash.db"
    now = int(time.time())
    start = (now // HOUR_S - HISTORY_H) * HOUR_S
    # Learned until 4 hours ago: the cycles of the last hours each have an hour to learn.
    tokens = prepare(db, now // HOUR_S * HOUR_S - 5 * HOUR_S)
    stats = Stats()
    server = Server(tmp_path, db, tokens["b0"])
    restarts: list[float] = []
    try:
        # The first daemon runs without its scheduler (an API-only replica): the hours of
        # the scheduler's window go by unplanned until a restarted one catches them up.
        first_start = server.start(scheduler=False)
        deadline = time.monotonic() + 120
        gateways = []
        for bid in BUILDINGS:
            rows = make_samples(random.Random(rng.random()), start, now - 60)
            if bid == "b0":  # two gateways share b0's slots: even and odd 5 minutes
                gateways.append(Gateway(server.base, tokens["b0-second"], bid, rows[1::2],
                                        random.Random(rng.random()), stats, deadline))  # fmt: skip
                rows = rows[0::2]
            gateways.append(Gateway(server.base, tokens[bid], bid, rows,
                                    random.Random(rng.random()), stats, deadline))  # fmt: skip
        operator = Operator(server.base, tokens["operator"], random.Random(rng.random()), stats)
        for thread in [*gateways, operator]:
            thread.start()
        for k in range(KILLS):
            time.sleep(rng.uniform(0.8, 2.5))
            if k == 1:  # this one while a cycle computes or writes
                operator.in_flight.wait(timeout=10)
                time.sleep(rng.uniform(0.05, 0.3))
            server.kill9()
            time.sleep(rng.uniform(0.0, 0.3))
            restarts.append(server.start())
        for g in gateways:
            g.join(timeout=max(1.0, deadline - time.monotonic()))
            assert not g.is_alive(), "a gateway did not finish streaming"
        operator.stop.set()
        operator.join(timeout=60)
        # The scheduler catches up every hour of its window with no run recorded.
        due = (int(time.time()) - 2 * 60) // HOUR_S * HOUR_S
        window = [due - k * HOUR_S for k in range(CATCH_UP_H)]
        settle = time.monotonic() + 60
        while time.monotonic() < settle:
            with make_engine(f"sqlite:///{db}").connect() as conn:
                n = conn.execute(
                    text("SELECT count(*) FROM cycle_runs WHERE hour_ts >= :h"),
                    {"h": window[-1]},
                ).scalar()
            if n is not None and n >= len(window) * len(BUILDINGS):
                break
            time.sleep(0.5)
    finally:
        server.stop()
    acked: dict[str, dict[int, Row]] = {b: {} for b in BUILDINGS}
    for g in gateways:
        acked[g.building].update(g.acked)
    figures = check_database(db, acked, window)
    assert max(restarts) <= MAX_RESTART_S, restarts
    log = server.log.read_text()
    assert "Traceback" not in log, log[-3000:]
    summary = {
        "requests": stats.requests, "kills": KILLS,
        "acknowledged_samples": sum(map(len, acked.values())), "samples_lost": 0,
        "transport_errors": stats.transport_errors, "server_errors_5xx": stats.server_errors,
        "cycles_answered": stats.cycles_ok, "first_start_s": round(first_start, 2),
        "restart_to_action_s": [round(r, 2) for r in restarts], **figures,
    }  # fmt: skip
    print("crash-recovery figures:", json.dumps(summary))
    assert stats.server_errors == 0, summary


def test_concurrent_writers_of_one_hour_leave_a_complete_hourly_row(engine: Any) -> None:
    """The race the crash test found, made deterministic: writer B reads the hour while
    writer A's samples are not yet committed. B must wait for A (the building lock) and
    then resample all 12 samples, on both back-ends."""
    from service.repo.telemetry import add_samples, get_hourly

    factory = make_sessionmaker(engine)
    hour = 1_700_000_000 // HOUR_S * HOUR_S
    rows = [(hour + 300 * k, 20.0 + k, 1.0, 0.0, 1.0, 0.0, False) for k in range(12)]
    with factory() as s:
        create_building(s, building_id="b", name="b", timezone="UTC", p_hp_max_kw=3.0,
                        p_bh_max_kw=6.0)  # fmt: skip
        s.commit()
    a = factory()
    add_samples(a, building_id="b", samples=rows[0::2], received_ts=hour + HOUR_S)
    errors: list[BaseException] = []

    def writer_b() -> None:
        try:
            with factory() as b:
                add_samples(b, building_id="b", samples=rows[1::2], received_ts=hour + HOUR_S)
                b.commit()
        except BaseException as exc:  # reported below
            errors.append(exc)

    thread = threading.Thread(target=writer_b)
    thread.start()
    time.sleep(0.5)  # B is now waiting for A's lock (before the fix: B read the hour here)
    a.commit()
    a.close()
    thread.join(timeout=30)
    assert not thread.is_alive() and not errors, errors
    with factory() as s:
        hourly = get_hourly(s, building_id="b", start_ts=hour, end_ts=hour + HOUR_S)
    assert int(hourly.n_samples[0]) == 12
    assert_allclose(hourly.values[0, 0], np.mean([r[1] for r in rows]))
