"""Fleet cycle benchmark: one steady-state hour of N buildings, seconds per phase and peak
memory, on SQLite and on PostgreSQL, with the daemon's settings.

    .venv/bin/python bench/fleet_cycle.py [--n 1 100 1000 10000] [--backend sqlite postgres]
        [--history-h 672] [--samples-h H] [--history-days D] [--batch-size 1000]
        [--skip sqlite:10000] [--workers 1] [--json out]

Each building is a synthetic 2R1C house (its own θ_state, drawn inside the physical bounds)
under a weather-compensated heat pump, with ``--history-h`` hourly rows (default 672 h:
the daemon's ``cycle_history_days`` of 28 days), 5-minute telemetry for the newest
``--samples-h`` of those hours (bulk-inserted: executemany on SQLite, COPY on PostgreSQL,
then ``VACUUM (ANALYZE)``), and a first parameter version learned up to two hours before
the measured hour, so that hour is a steady-state one: online update, one calibration step
and the MPC for every building. The cycle runs with the daemon's defaults
(the daemon's ``cycle_history_days`` unless ``--history-days``).

The 5-minute samples default to the hours a steady-state hour resamples and reads
(:func:`service.cycle.storage.window.steady_history_h`, 168 h): older samples are never read by
a steady-state hour (its resample step scans, and its load reads, only that look-back;
only a first fit or an initial recalibration reads the whole history), so the figures are
those of a fleet with 28 days of samples, at a fifth of the population time and disk
(10 000 × 28 days × 288 samples would be 80 M rows). ``--samples-h 672`` populates all of
them, to check that.
Besides the wall time per phase it reports the measuring process's CPU time (user +
system): on a machine shared with other work, wall time is what contention makes of it,
while CPU time is what the cycle itself spent (SQLite's work included; a PostgreSQL
server's is not).

Population and measurement run in separate child processes, so the reported peak RSS
(``resource.getrusage`` maxrss of the measuring process: imports, reads, tensors) is the
cycle's own. The cycle runs with one torch thread (the daemon's default). PostgreSQL:
``BLDGCTL_BENCH_POSTGRES_URL`` (default ``postgresql+psycopg://postgres@127.0.0.1:5432/test``);
each run gets a schema of its own, dropped afterwards.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
H = 3600
HOUR = 1_700_000_000 // H * H  # the measured hour (UTC)
PG_DEFAULT = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def _daemon_history_h() -> int:
    """Hours of the daemon's default look-back (``cycle_history_days``)."""
    from service.core.settings import Settings
    from service.cycle.storage.window import full_history_h

    return full_history_h(Settings(database_url="sqlite://"))


def _steady_history_h(history_days: int | None) -> int:
    """The hours a steady-state hour reads and resamples under these settings."""
    from service.core.settings import CycleSettings, Settings
    from service.cycle.storage.window import steady_history_h

    days: dict[str, Any] = {} if history_days is None else {"history_days": history_days}
    return steady_history_h(Settings(database_url="sqlite://", cycle=CycleSettings(**days)))


def synthetic(n: int, hours: int, seed: int = 0) -> dict[str, Any]:
    """Hourly weather, powers and simulated indoor temperatures of n houses, (n, hours)."""
    from controller.model.params import ThermalParams
    from controller.model.thermal import simulate_hours

    rng = np.random.default_rng(seed)
    theta = {
        "C": rng.uniform(2.0, 6.0, n), "R_m": rng.uniform(1.0, 2.5, n),
        "R_out": rng.uniform(3.0, 7.0, n), "T_m": rng.uniform(19.0, 21.0, n),
        "eta": np.full(n, 0.99), "alpha": rng.uniform(1.0, 4.0, n),
    }  # fmt: skip
    start = HOUR - hours * H
    t = start + H * np.arange(hours)
    hod = (t % 86400) / 3600.0
    t_out = 4.0 + 5.0 * np.sin(2 * np.pi * (hod - 9) / 24)[None] + rng.normal(0, 1.0, (n, 1))
    t_out = t_out + rng.normal(0, 0.3, (n, hours))
    q_sol = np.clip(600 * np.sin(np.pi * (hod - 6) / 12), 0, None)[None].repeat(n, 0)
    p_hp = np.clip(0.18 * (21.0 - t_out) + rng.normal(0, 0.15, (n, hours)), 0.0, 3.0)
    u = np.stack([p_hp, np.zeros_like(p_hp)], -1)
    tensors = {k: torch.as_tensor(v) for k, v in theta.items()}
    params = ThermalParams.create(
        C=tensors["C"], R_m=tensors["R_m"], R_out=tensors["R_out"], T_m=tensors["T_m"],
        eta=tensors["eta"], alpha=tensors["alpha"],
    )  # fmt: skip
    x = simulate_hours(
        params, torch.full((n,), 20.0, dtype=torch.float64), torch.as_tensor(u),
        torch.as_tensor(t_out), torch.as_tensor(q_sol),
    ).numpy()  # fmt: skip
    x_start = np.concatenate([np.full((n, 1), 20.0), x[:, :-1]], 1)
    return {"theta": theta, "t": t, "t_out": t_out, "q_sol": q_sol, "u": u, "x0": x_start, "x1": x}


def populate(url: str, n: int, hours: int, samples_h: int) -> dict[str, float]:
    """Create the fleet in a migrated database; seconds per step."""
    from sqlalchemy import insert

    from controller.learning import CalibrationState, RewardWeights, initial_cost_guess
    from service.db.engine import make_engine
    from service.db.models import Building, ParamVersion

    t0 = time.perf_counter()
    d = synthetic(n, hours)
    t_sim = time.perf_counter() - t0
    engine = make_engine(url)
    ids = [f"b{k:05d}" for k in range(n)]
    learned = HOUR - 2 * H
    schedule = [18.0] * 6 + [21.0] * 16 + [18.0] * 2
    w = RewardWeights()
    guess = initial_cost_guess(w, torch.tensor([[3.0, 6.0]], dtype=torch.float64))
    cost = guess
    state = CalibrationState.start(cost).to_json()[0]
    theta_cost = cost.to_dicts()[0]
    buildings = [
        {
            "id": b, "name": b, "timezone": "Europe/Berlin", "p_hp_max_kw": 3.0,
            "p_bh_max_kw": 6.0, "comfort_schedule_c": schedule, "calibration_mode": "online",
            "w_c": w.w_c, "w_e": w.w_e, "w_d": w.w_d, "created_ts": 0, "updated_ts": 0,
            "learned_until_ts": learned, "calibration_needed": False, "calibrated_w_c": w.w_c,
            "calibrated_w_e": w.w_e, "calibrated_w_d": w.w_d, "online_rejections": 0,
        }
        for b in ids
    ]  # fmt: skip
    versions = [
        {
            "building_id": b, "version": 1, "reason": "initial-fit", "created_ts": 0,
            "theta_state": {k: float(v[i]) for k, v in d["theta"].items()},
            "theta_cost": theta_cost, "calibration_state": state, "learned_until_ts": learned,
            "losses": {}, "identifiability": None,
        }
        for i, b in enumerate(ids)
    ]  # fmt: skip
    t1 = time.perf_counter()
    with engine.begin() as conn:
        conn.execute(insert(Building), buildings)
        conn.execute(insert(ParamVersion), versions)
    t2 = time.perf_counter()
    _insert_hourly(engine, ids, d)
    t3 = time.perf_counter()
    # 5-minute samples of the newest ``samples_h`` hours: T_in linear within each hour,
    # the rest constant (the hourly rows of those hours are their means).
    k0 = hours - min(samples_h, hours)
    frac = np.arange(12) / 12.0
    t_in = d["x0"][:, k0:, None] + (d["x1"] - d["x0"])[:, k0:, None] * frac
    ts = (d["t"][k0:, None] + 300 * np.arange(12)).reshape(-1)
    recent = {**d, "t_out": d["t_out"][:, k0:], "q_sol": d["q_sol"][:, k0:], "u": d["u"][:, k0:]}
    _insert_samples(engine, ids, ts, t_in, recent)
    t4 = time.perf_counter()
    if engine.dialect.name == "postgresql":
        # The state of a database in operation: autovacuum keeps insert-only tables
        # vacuumed (PostgreSQL ≥ 13), so their visibility map allows index-only scans.
        with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
            conn.exec_driver_sql("VACUUM (ANALYZE)")
    engine.dispose()
    return {"simulate_s": t_sim, "buildings_s": t2 - t1, "hourly_s": t3 - t2, "samples_s": t4 - t3,
            "samples": float(t_in.size), "hourly_rows": float(n * hours)}  # fmt: skip


def _hourly_means(d: dict[str, Any]) -> np.ndarray:
    """(n, hours) the hourly means of T_in linear within each hour (12 samples)."""
    frac = np.arange(12) / 12.0
    return d["x0"] + (d["x1"] - d["x0"]) * frac.mean()


def _insert_hourly(engine: Any, ids: list[str], d: dict[str, Any]) -> None:
    """Every building's hourly rows (12 samples each, covered), streamed per building:
    executemany on SQLite, COPY on PostgreSQL."""
    means = _hourly_means(d)
    hours = d["t"].tolist()
    cols = (
        "building_id, hour_ts, t_in_c, t_out_c, q_sol_wm2, p_hp_kw, p_bh_kw, coverage, "
        "n_samples, missing, defrost, computed_ts"
    )
    raw = engine.raw_connection()
    try:
        cur = raw.cursor()
        if engine.dialect.name == "postgresql":
            with cur.copy(f"COPY telemetry_hourly ({cols}) FROM STDIN") as copy:
                for i, b in enumerate(ids):
                    copy.write("".join(
                        f"{b}\t{h}\t{m!r}\t{o!r}\t{q!r}\t{p!r}\t0\t1\t12\tf\tf\t{HOUR}\n"
                        for h, m, o, q, p in zip(
                            hours, means[i].tolist(), d["t_out"][i].tolist(),
                            d["q_sol"][i].tolist(), d["u"][i, :, 0].tolist(), strict=True,
                        )
                    ))  # fmt: skip
        else:
            marks = "?, ?, ?, ?, ?, ?, 0, 1, 12, 0, 0, ?"
            sql = f"INSERT INTO telemetry_hourly ({cols}) VALUES ({marks})"
            for i, b in enumerate(ids):
                cur.executemany(sql, zip(
                    [b] * len(hours), hours, means[i].tolist(), d["t_out"][i].tolist(),
                    d["q_sol"][i].tolist(), d["u"][i, :, 0].tolist(), [HOUR] * len(hours),
                    strict=True,
                ))  # fmt: skip
        raw.commit()
    finally:
        raw.close()


def _insert_samples(
    engine: Any, ids: list[str], ts: np.ndarray, t_in: np.ndarray, d: dict[str, Any]
) -> None:
    n = len(ids)
    t_out = np.repeat(d["t_out"], 12, axis=1)
    q_sol = np.repeat(d["q_sol"], 12, axis=1)
    p_hp = np.repeat(d["u"][:, :, 0], 12, axis=1)
    t_in = t_in.reshape(n, -1)
    ts_list = ts.tolist()
    cols = "building_id, ts, t_in_c, t_out_c, q_sol_wm2, p_hp_kw, p_bh_kw, defrost, received_ts"
    raw = engine.raw_connection()
    try:
        if engine.dialect.name == "postgresql":
            cur = raw.cursor()
            with cur.copy(f"COPY telemetry ({cols}) FROM STDIN") as copy:
                for i, b in enumerate(ids):
                    lines = "".join(
                        f"{b}\t{t}\t{a:.4f}\t{o:.3f}\t{q:.1f}\t{p:.4f}\t0\tf\t0\n"
                        for t, a, o, q, p in zip(
                            ts_list, t_in[i].tolist(), t_out[i].tolist(), q_sol[i].tolist(),
                            p_hp[i].tolist(), strict=True,
                        )
                    )  # fmt: skip
                    copy.write(lines)
        else:
            cur = raw.cursor()
            sql = f"INSERT INTO telemetry ({cols}) VALUES (?, ?, ?, ?, ?, ?, 0, 0, 0)"
            for i, b in enumerate(ids):
                cur.executemany(
                    sql,
                    zip([b] * len(ts_list), ts_list, t_in[i].tolist(), t_out[i].tolist(),
                        q_sol[i].tolist(), p_hp[i].tolist(), strict=True),
                )  # fmt: skip
        raw.commit()
    finally:
        raw.close()


def measure(
    url: str,
    n: int,
    history_days: int | None,
    batch_size: int,
    shard: tuple[int, int] = (0, 1),
) -> dict[str, Any]:
    """Run the measured hour once (in this process) for the buildings of ``shard`` (k of
    n shards, :func:`service.cycle.scheduling.leader.shard_of`); phases, totals and peak memory."""
    from service.core.clock import ManualClock
    from service.core.settings import CycleSettings, Settings
    from service.cycle.scheduling.leader import shard_of
    from service.cycle.scheduling.runner import building_ids, run_due_report
    from service.db.engine import make_engine
    from service.db.session import make_sessionmaker

    # The daemon's settings (its cycle_history_days unless --history-days says otherwise).
    days: dict[str, Any] = {} if history_days is None else {"history_days": history_days}
    settings = Settings(
        database_url=url, cycle=CycleSettings(batch_size=batch_size, torch_threads=1, **days)
    )
    engine = make_engine(url)
    factory = make_sessionmaker(engine)
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    rss0 = usage0.ru_maxrss
    t0 = time.perf_counter()
    ids = [b for b in building_ids(factory) if shard_of(b, shard[1]) == shard[0]]
    report = run_due_report(
        factory, at_ts=HOUR + 120, settings=settings, clock=ManualClock(HOUR + 120), only=ids
    )
    wall = time.perf_counter() - t0
    usage = resource.getrusage(resource.RUSAGE_SELF)
    cpu = usage.ru_utime + usage.ru_stime - usage0.ru_utime - usage0.ru_stime
    engine.dispose()
    sources = [o.source for o in report.outcomes]
    return {
        "n": len(ids), "wall_s": wall, "cpu_s": cpu, "phases_s": report.phases_s,
        "chunks": report.chunks,
        "mpc": sources.count("mpc"), "fallback": sources.count("fallback"),
        "skipped": len(report.skipped),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_before_mib": rss0 / 1024,
        "reasons": sorted({o.reason for o in report.outcomes if o.source == "fallback"})[:3],
    }  # fmt: skip


def _child(args: list[str]) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, __file__, *args], check=True, capture_output=True, text=True,
        cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def _parallel(common: list[str], url: str, n: int, workers: int) -> dict[str, Any]:
    """The same hour (on a copy of the state: learning does not repeat, so the hour is
    re-run from scratch by deleting its runs and versions first) over ``workers``
    concurrent processes, one shard each; wall time of the slowest."""
    from sqlalchemy import create_engine, text

    eng = create_engine(url)
    with eng.begin() as conn:  # undo the measured hour: the state it started from
        conn.execute(text("DELETE FROM cycle_runs"))
        conn.execute(text("DELETE FROM plans"))
        conn.execute(text("DELETE FROM param_versions WHERE version > 1"))
        conn.execute(
            text("UPDATE buildings SET learned_until_ts = :t, online_rejections = 0"),
            {"t": HOUR - 2 * H},
        )
    eng.dispose()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    t0 = time.perf_counter()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                __file__,
                *common,
                "--_shard",
                str(k),
                str(workers),
                "--_measure",
                url,
                str(n),
            ],
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
            env=env,
        )
        for k in range(workers)
    ]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in procs]
    wall = time.perf_counter() - t0
    return {"workers": workers, "wall_s_incl_start": wall,
            "cycle_wall_s": max(o["wall_s"] for o in outs),
            "mpc": sum(o["mpc"] for o in outs), "per_worker": outs}  # fmt: skip


def _database(backend: str, tmp: Path) -> tuple[str, Any]:
    from service.db.migrate import upgrade_url

    if backend == "sqlite":
        url = f"sqlite:///{tmp / f'fleet-{secrets.token_hex(3)}.db'}"
        upgrade_url(url)
        return url, None
    from sqlalchemy import create_engine
    from sqlalchemy.engine import make_url

    base = os.environ.get("BLDGCTL_BENCH_POSTGRES_URL", PG_DEFAULT)
    schema = f"bldgctl_bench_{secrets.token_hex(4)}"
    admin = create_engine(base)
    with admin.begin() as conn:
        conn.exec_driver_sql(f'CREATE SCHEMA "{schema}"')
    admin.dispose()
    in_schema = make_url(base).update_query_dict({"options": f"-csearch_path={schema}"})
    rendered = in_schema.render_as_string(hide_password=False)
    upgrade_url(rendered)

    def drop() -> None:
        eng = create_engine(base)
        with eng.begin() as conn:
            conn.exec_driver_sql(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE')
        eng.dispose()

    return rendered, drop


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--n", type=int, nargs="+", default=[1, 100, 1000, 10000])
    p.add_argument(
        "--backend", nargs="+", default=["sqlite", "postgres"], choices=["sqlite", "postgres"]
    )
    p.add_argument(
        "--history-h", type=int, default=_daemon_history_h(),
        help="hours of hourly rows per building (default: the daemon's cycle_history_days)",
    )  # fmt: skip
    p.add_argument(
        "--samples-h", type=int, default=None,
        help="newest hours with 5-minute samples (default: the hours a steady-state hour "
        "resamples and reads, service.cycle.storage.window.steady_history_h; at most --history-h)",
    )  # fmt: skip
    p.add_argument(
        "--history-days", type=int, default=None,
        help="the cycle's cycle_history_days (default: the daemon's)",
    )  # fmt: skip
    p.add_argument("--batch-size", type=int, default=1000)
    p.add_argument("--skip", nargs="*", default=[], help="backend:N pairs not to run")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--_populate", nargs=2, help=argparse.SUPPRESS)
    p.add_argument("--_measure", nargs=2, help=argparse.SUPPRESS)
    p.add_argument("--_shard", nargs=2, type=int, default=[0, 1], help=argparse.SUPPRESS)
    p.add_argument(
        "--workers",
        type=int,
        default=1,
        help="PostgreSQL: also time the hour split over this many worker processes "
        "(shards of BLDGCTL_CYCLE_SHARDS, as `bldgctl worker` replicas do)",
    )
    a = p.parse_args()
    samples_h = min(a.history_h, a.samples_h or _steady_history_h(a.history_days))
    if a._populate:
        print(json.dumps(populate(a._populate[0], int(a._populate[1]), a.history_h, samples_h)))
        return
    if a._measure:
        shard = (a._shard[0], a._shard[1])
        got = measure(a._measure[0], int(a._measure[1]), a.history_days, a.batch_size, shard)
        print(json.dumps(got))
        return
    results = []
    print(
        f"{os.cpu_count()} CPUs visible; torch threads 1; hourly rows {a.history_h} h, "
        f"5-minute samples {samples_h} h; cycle_history_days "
        f"{a.history_days or _daemon_history_h() // 24}; chunks of {a.batch_size}"
    )
    with tempfile.TemporaryDirectory(prefix="bldgctl-fleet-") as tmp:
        for backend in a.backend:
            for n in a.n:
                if f"{backend}:{n}" in a.skip:
                    print(f"{backend:8s} N={n:>6d}  skipped (--skip)")
                    continue
                url, drop = _database(backend, Path(tmp))
                try:
                    hist = ["--history-h", str(a.history_h), "--samples-h", str(samples_h)]
                    if a.history_days is not None:
                        hist += ["--history-days", str(a.history_days)]
                    pop = _child([*hist, "--_populate", url, str(n)])
                    common = [*hist, "--batch-size", str(a.batch_size)]
                    res = _child([*common, "--_measure", url, str(n)])
                    if backend == "postgres" and a.workers > 1:
                        res["parallel"] = _parallel(common, url, n, a.workers)
                finally:
                    if drop:
                        drop()
                    elif url.startswith("sqlite:///"):
                        for suffix in ("", "-wal", "-shm"):
                            Path(url.removeprefix("sqlite:///") + suffix).unlink(missing_ok=True)
                res.update(backend=backend, populate=pop)
                results.append(res)
                ph = res["phases_s"]
                print(
                    f"{backend:8s} N={n:>6d}  total {res['wall_s']:7.2f} s "
                    f"(cpu {res['cpu_s']:6.2f} s)  "
                    + "  ".join(
                        f"{k} {ph[k]:.2f}"
                        for k in (
                            "resample",
                            "load",
                            "forecast",
                            "learn",
                            "calibrate",
                            "solve",
                            "write",
                        )
                    )
                    + f"  peak RSS {res['peak_rss_mib']:.0f} MiB  mpc {res['mpc']}/{n}"
                    + f"  (populate {sum(v for k, v in pop.items() if k.endswith('_s')):.0f} s)",
                    flush=True,
                )
                if "parallel" in res:
                    par = res["parallel"]
                    print(
                        f"{backend:8s} N={n:>6d}  {par['workers']} worker processes (shards): "
                        f"hour in {par['cycle_wall_s']:.2f} s (slowest worker), "
                        f"mpc {par['mpc']}/{n}",
                        flush=True,
                    )
    if a.json:
        a.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
