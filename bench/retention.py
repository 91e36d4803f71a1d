"""Retention benchmark: one building with years of history, before and after the purge.

    .venv/bin/python bench/retention.py [--years 3] [--repeat 1] [--json out]

The building is the synthetic 2R1C house of ``bench/fleet_cycle.py`` with ``--years`` of
5-minute telemetry and hourly rows (bulk-inserted with executemany), and for every hour
of those years what the daemon would have stored: a plan (24 steps), a cycle-run record
and a parameter version (the daemon publishes at most one an hour). The newest version
was learned up to two hours before the measured hour, which is therefore a steady-state
hour of the hourly cycle.

It reports the SQLite file's size (with its WAL, after a checkpoint), then on one copy
of that file the steady-state hour's cycle (``before``) and on another the daemon's
purge with its default retention settings (time, rows deleted per table, size after),
followed by the same hour's cycle (``after``). Each cycle runs in a fresh child process
(imports and warm-up included alike) on a copy of the same state, ``--repeat`` times.
SQLite only.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
from fleet_cycle import HOUR, populate  # noqa: E402

H = 3600


def _fill_history(url: str, hours: int) -> dict[str, float]:
    """Plans, cycle runs and parameter versions, one per hour before the measured hour."""
    from sqlalchemy import select

    from service.db.engine import make_engine
    from service.db.models import ParamVersion

    engine = make_engine(url)
    with engine.connect() as conn:
        v1 = conn.execute(select(ParamVersion)).one()
    engine.dispose()
    t0 = time.perf_counter()
    path = url.removeprefix("sqlite:///")
    conn = sqlite3.connect(path)
    first = HOUR - hours * H
    step = json.dumps([{"ts": 0, "p_hp_kw": 1.0, "p_bh_kw": 0.0, "t_in_c": 20.5}] * 24)
    phases = json.dumps({"resample": 0.01, "learn": 0.2, "solve": 0.1})
    b = v1.building_id
    hours_ts = [first + k * H for k in range(hours - 2)]
    conn.executemany(
        "INSERT INTO plans (building_id, hour_ts, source, setpoint_c, p_hp_kw, p_bh_kw, "
        "steps, reason, param_version, generated_ts, forecast_sources) VALUES "
        "(?, ?, 'mpc', 20.5, 1.0, 0.0, ?, 'planned', 1, ?, NULL)",
        ((b, h, step, h + 120) for h in hours_ts),
    )
    conn.executemany(
        "INSERT INTO cycle_runs (building_id, hour_ts, started_ts, finished_ts, source, "
        "reason, param_version, phases, learning) VALUES (?, ?, ?, ?, 'mpc', 'planned', 1, "
        "?, NULL)",
        ((b, h, h + 120, h + 121, phases) for h in hours_ts),
    )
    theta, cost = json.dumps(v1.theta_state), json.dumps(v1.theta_cost)
    state = json.dumps(v1.calibration_state)
    # Older versions 1 … n-1 an hour apart; the existing version becomes the newest.
    conn.execute(
        "UPDATE param_versions SET version = ?, created_ts = ? WHERE id = ?",
        (len(hours_ts) + 1, HOUR - 2 * H, v1.id),
    )
    conn.executemany(
        "INSERT INTO param_versions (building_id, version, theta_state, theta_cost, losses, "
        "identifiability, reason, created_ts, learned_until_ts, calibration_state) VALUES "
        "(?, ?, ?, ?, '{}', NULL, ?, ?, ?, ?)",
        (
            (b, k + 1, theta, cost, "initial-fit" if k == 0 else "online-update", h, h, state)
            for k, h in enumerate(hours_ts)
        ),
    )
    conn.commit()
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.close()
    return {"history_s": time.perf_counter() - t0, "hourly_records": float(len(hours_ts))}


def _size(path: Path) -> int:
    conn = sqlite3.connect(path)
    conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    conn.close()
    wal = Path(f"{path}-wal")
    return path.stat().st_size + (wal.stat().st_size if wal.exists() else 0)


def _counts(path: Path) -> dict[str, int]:
    conn = sqlite3.connect(path)
    tables = ["telemetry", "telemetry_hourly", "plans", "cycle_runs", "param_versions"]
    out = {t: int(conn.execute(f"SELECT count(*) FROM {t}").fetchone()[0]) for t in tables}
    conn.close()
    return out


def _child(args: list[str]) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, __file__, *args], check=True, capture_output=True, text=True,
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def _cycle(url: str) -> dict[str, Any]:
    from fleet_cycle import measure

    got = measure(url, 1, None, 1000)
    return {"wall_s": got["wall_s"], "cpu_s": got["cpu_s"], "mpc": got["mpc"],
            "phases_s": got["phases_s"], "reasons": got["reasons"]}  # fmt: skip


def _purge(url: str) -> dict[str, Any]:
    from service.core.settings import Settings
    from service.db.engine import make_engine
    from service.retention import purge

    engine = make_engine(url)
    t0 = time.perf_counter()
    report = purge(engine, Settings(database_url=url), now_ts=HOUR + 120)
    wall = time.perf_counter() - t0
    engine.dispose()
    return {"purge_s": wall, "deleted": report.deleted}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--years", type=float, default=3.0)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--json", type=Path)
    p.add_argument("--_cycle", help=argparse.SUPPRESS)
    p.add_argument("--_purge", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a._cycle:
        print(json.dumps(_cycle(a._cycle)))
        return
    if a._purge:
        print(json.dumps(_purge(a._purge)))
        return
    from service.db.migrate import upgrade_url

    hours = int(a.years * 8760)
    with tempfile.TemporaryDirectory(prefix="bldgctl-retention-") as tmp:
        base = Path(tmp) / "base.db"
        url = f"sqlite:///{base}"
        upgrade_url(url)
        t0 = time.perf_counter()
        pop = populate(url, 1, hours, hours)
        pop.update(_fill_history(url, hours))
        pop["populate_s"] = time.perf_counter() - t0
        size_before = _size(base)
        rows_before = _counts(base)
        print(f"{a.years:g} years: {rows_before} rows, {size_before / 2**20:.1f} MiB "
              f"(populated in {pop['populate_s']:.0f} s)", flush=True)  # fmt: skip
        before, after, purges = [], [], []
        size_after, rows_after = 0, {}
        for r in range(a.repeat):
            one = Path(tmp) / f"before{r}.db"
            shutil.copyfile(base, one)
            before.append(_child(["--_cycle", f"sqlite:///{one}"]))
            one.unlink()
            two = Path(tmp) / f"after{r}.db"
            shutil.copyfile(base, two)
            purges.append(_child(["--_purge", f"sqlite:///{two}"]))
            size_after, rows_after = _size(two), _counts(two)
            after.append(_child(["--_cycle", f"sqlite:///{two}"]))
            two.unlink()
            print(f"run {r}: cycle before {before[-1]['wall_s']:.2f} s; purge "
                  f"{purges[-1]['purge_s']:.1f} s; cycle after {after[-1]['wall_s']:.2f} s",
                  flush=True)  # fmt: skip
        result = {
            "years": a.years, "populate": pop, "size_before_bytes": size_before,
            "size_after_bytes": size_after, "rows_before": rows_before, "rows_after": rows_after,
            "purge": purges, "cycle_before": before, "cycle_after": after,
        }  # fmt: skip
    print(f"size {size_before / 2**20:.1f} → {size_after / 2**20:.1f} MiB; rows after "
          f"{rows_after}")  # fmt: skip
    if a.json:
        a.json.write_text(json.dumps(result, indent=2))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
