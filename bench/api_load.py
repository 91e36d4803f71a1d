"""``GET /action`` under load: one uvicorn worker, 64 connections, a fixed duration, while
the hourly cycle of a fleet runs in the same server.

    .venv/bin/python bench/api_load.py [--duration 10] [--connections 64] [--fleet 200]
        [--cycle serve|thread|child|none] [--cycle-nice N] [--switch-interval S]
        [--rates 0 2000] [--client auto|wrk|httpx]

The server is a child process (``create_app`` under uvicorn, one worker, access log off)
on a fresh SQLite database with ``--fleet`` synthetic buildings (``bench/fleet_cycle.py``),
whose cycle a lifespan thread re-runs back to back for the whole measurement (re-running
an hour is safe: plans are replaced, learning does not repeat). ``--cycle`` places the
computation: ``serve`` (the default) as ``bldgctl serve`` places an hour of ``--fleet``
buildings (``cycle_in_child_process=auto``: from ``cycle_child_min_buildings`` on, the
scheduler's child process, whose plans the thread then announces); ``thread`` in that
thread, sharing the API's GIL; ``child`` in the child whatever the fleet. Either runs
``--cycle-nice`` (default 10, serve's ``cycle_nice``) below the API's CPU priority. Each
run's plans invalidate the cached action, as in production. Each request is a gateway
key's ``GET /v1/buildings/{id}/action`` without ``If-None-Match`` (a full 200 body).

The load generator is ``wrk`` (C; ``apt-get install -y wrk``) when it is installed: it
produces this rate from one thread; the fallback, asyncio + httpx with 64 connections,
is itself CPU-bound below ~1000 requests/s on 2 cores, and the report says which ran.
Each of ``--rates`` is one wrk run on the same server: 0 is the goal's test (every
connection sends its next request as soon as it has its answer: the most the server
serves, and the latency at that saturation, which for a closed loop of 64 connections is
at least 64 / throughput); a rate paces the connections to that many requests/s in all,
for the latency at that load. Prints requests/s, p50 and p99 latency, and the cycles
completed during each run.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections import Counter
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager, suppress
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class StallWatch:
    """In the server: how late its event loop wakes from 1 ms sleeps, and what the
    cycle's thread was doing when it woke more than 15 ms late; garbage collections over
    5 ms (after start-up). Written to ``path`` as JSON at each stall."""

    def __init__(self, path: Path, cycle_thread: threading.Thread) -> None:
        self.path, self.thread = path, cycle_thread
        self.stalls: list[dict[str, Any]] = []
        self.collections: list[dict[str, Any]] = []
        self._gc_start = 0.0
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._gc_start = time.perf_counter()
            return
        took = time.perf_counter() - self._gc_start
        if took > 0.005:
            self.collections.append({"generation": info["generation"], "ms": 1e3 * took,
                                     "thread": threading.current_thread().name})  # fmt: skip

    async def probe(self) -> None:
        while True:
            t0 = time.perf_counter()
            await asyncio.sleep(0.001)
            late = time.perf_counter() - t0 - 0.001
            if late > 0.015:
                frame = sys._current_frames().get(self.thread.ident or -1)
                stack = traceback.extract_stack(frame)[-4:] if frame is not None else []
                self.stalls.append({"ms": 1e3 * late, "cycle_thread": [
                    f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in stack]})  # fmt: skip
                self._write()

    def _write(self) -> None:
        self.path.write_text(json.dumps({"stalls": self.stalls, "gc": self.collections}))

    def close(self) -> None:
        gc.callbacks.remove(self._on_gc)
        self._write()


def serve(url: str, port: int, cycle: str, stats: Path, switch_s: float, nice: int) -> None:
    """The server process: the app, and (``cycle`` thread or child) a thread re-running
    the cycle, in this process or through the scheduler's child process."""
    import uvicorn
    from fastapi import FastAPI
    from fleet_cycle import HOUR

    from service.api.app import create_app
    from service.api.runtime import freeze_after_startup, set_switch_interval, uvicorn_options
    from service.core.clock import ManualClock
    from service.core.settings import CycleSettings, RateLimitSettings, Settings
    from service.cycle.scheduling.priority import lower_this_thread
    from service.cycle.scheduling.runner import building_ids, run_due_report
    from service.cycle.scheduling.scheduler import ChildProcessCycles
    from service.plan_events import notify_plans_changed

    # rate_limit.rps=0: the load is one key's, far past any per-key rate limit.
    settings = Settings(
        database_url=url,
        cycle=CycleSettings(history_days=5, scheduler_enabled=False),
        rate_limit=RateLimitSettings(rps=0),
    )
    set_switch_interval(switch_s or settings.gil_switch_interval_s)  # as `bldgctl serve`
    stop = threading.Event()
    done: list[float] = []
    child = ChildProcessCycles(settings, nice=nice) if cycle == "child" else None

    def loop(app: FastAPI) -> None:
        if child is None:
            lower_this_thread(nice)  # as serve's scheduler thread
        ids = building_ids(app.state.sessionmaker)
        while not stop.is_set():
            t0 = time.perf_counter()
            if child is None:
                run_due_report(
                    app.state.sessionmaker, at_ts=HOUR + 120, settings=settings,
                    clock=ManualClock(HOUR + 120), only=ids,
                )  # fmt: skip
            else:  # as HourlyScheduler with cycle_in_child_process
                child.run_due_cycles(HOUR + 120, ids, ManualClock(HOUR + 120))
                notify_plans_changed(ids)
            done.append(time.perf_counter() - t0)
            stats.write_text(json.dumps(done))

    @asynccontextmanager
    async def cycles(app: FastAPI) -> AsyncIterator[None]:
        thread = threading.Thread(target=loop, args=(app,), daemon=True)
        if cycle != "none":
            thread.start()
        watch = StallWatch(stats.with_name("stalls.json"), thread)
        probe = asyncio.create_task(watch.probe())
        yield
        stop.set()
        probe.cancel()
        watch.close()
        if child is not None:
            child.shutdown()

    # As `bldgctl serve`: uvloop + httptools when installed, start-up objects frozen.
    hooks = [cycles, freeze_after_startup]
    app = create_app(settings, clock=ManualClock(HOUR + 600), lifespan_hooks=hooks)
    uvicorn.run(app, host="127.0.0.1", port=port, log_level="warning", access_log=False,
                **uvicorn_options())  # fmt: skip


def _prepare(tmp: Path, fleet: int) -> tuple[str, str, str]:
    from fleet_cycle import HOUR, _steady_history_h, populate

    from service.core.clock import ManualClock
    from service.core.settings import CycleSettings, Settings
    from service.cycle.scheduling.runner import run_due_report
    from service.db.engine import make_engine
    from service.db.migrate import upgrade_url
    from service.db.session import make_sessionmaker
    from service.repo.keys import create_key

    url = f"sqlite:///{tmp / 'api.db'}"
    upgrade_url(url)
    # 5-minute samples for the hours a steady-state cycle reads (as bench/fleet_cycle.py).
    populate(url, fleet, 120, min(120, _steady_history_h(5)))
    engine = make_engine(url)
    factory = make_sessionmaker(engine)
    settings = Settings(database_url=url, cycle=CycleSettings(history_days=5))
    run_due_report(factory, at_ts=HOUR + 120, settings=settings, clock=ManualClock(HOUR + 120))
    with factory() as s:
        _, token = create_key(s, role="gateway", building_id="b00000")
        s.commit()
    engine.dispose()
    return url, token, "b00000"


def _wait_ready(port: int, token: str, path: str) -> None:
    import httpx

    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        # Refused connections mean the server is still starting: poll again.
        with suppress(httpx.TransportError):
            r = httpx.get(
                f"http://127.0.0.1:{port}{path}", headers={"Authorization": f"Bearer {token}"}
            )
            if r.status_code == 200:
                return
        time.sleep(0.2)
    raise RuntimeError("the server did not answer in 60 s")


_UNITS = {"us": 1e-3, "ms": 1.0, "s": 1e3}


def _ms(text: str) -> float:
    m = re.fullmatch(r"([0-9.]+)(us|ms|s)", text)
    assert m, text
    return float(m.group(1)) * _UNITS[m.group(2)]


def run_wrk(
    url: str, token: str, duration: int, connections: int, rate: float = 0.0
) -> dict[str, Any]:
    """wrk with ``connections`` connections: each sends its next request as soon as the
    last is answered, or, with a ``rate`` (requests/s in all), after a random pause
    averaging ``connections / rate`` seconds (wrk's ``delay()``; the latency is measured
    from the request's sending, so it is the server's answer time at that rate)."""
    cmd = ["wrk", "-t1", f"-c{connections}", f"-d{duration}s", "--latency",
           "-H", f"Authorization: Bearer {token}"]  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="bldgctl-wrk-") as tmp:
        if rate > 0:
            gap_ms = 1000.0 * connections / rate
            script = Path(tmp) / "pace.lua"
            script.write_text(f"function delay()\n  return math.random(0, {2 * gap_ms:.0f})\nend\n")
            cmd += ["-s", str(script)]
        out = subprocess.run([*cmd, url], check=True, capture_output=True, text=True).stdout
    rps = float(re.search(r"Requests/sec:\s+([0-9.]+)", out).group(1))  # type: ignore[union-attr]
    lat = dict(re.findall(r"^\s*(50|99)(?:\.0+)?%\s+(\S+)\s*$", out, flags=re.M))
    if not {"50", "99"} <= set(lat):
        raise RuntimeError(f"could not read wrk's latency distribution:\n{out}")
    errors = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    client = "wrk (1 thread)" + (f", paced to {rate:.0f} requests/s" if rate > 0 else "")
    return {"client": client, "rps": rps, "p50_ms": _ms(lat["50"]),
            "p99_ms": _ms(lat["99"]), "non_2xx": int(errors.group(1)) if errors else 0}  # fmt: skip


def run_httpx(url: str, token: str, duration: int, connections: int) -> dict[str, Any]:
    import httpx

    async def go() -> dict[str, Any]:
        lat: list[float] = []
        bad = 0
        limits = httpx.Limits(max_connections=connections, max_keepalive_connections=connections)
        headers = {"Authorization": f"Bearer {token}"}
        async with httpx.AsyncClient(limits=limits, headers=headers) as client:
            end = time.perf_counter() + duration

            async def worker() -> None:
                nonlocal bad
                while time.perf_counter() < end:
                    t0 = time.perf_counter()
                    r = await client.get(url)
                    lat.append(time.perf_counter() - t0)
                    bad += r.status_code != 200

            t0 = time.perf_counter()
            await asyncio.gather(*(worker() for _ in range(connections)))
            wall = time.perf_counter() - t0
        lat.sort()
        return {"client": "asyncio+httpx (client-bound: a lower bound)", "rps": len(lat) / wall,
                "p50_ms": 1e3 * lat[len(lat) // 2], "p99_ms": 1e3 * lat[int(len(lat) * 0.99)],
                "non_2xx": bad}  # fmt: skip

    return asyncio.run(go())


def machine_stalls(seconds: float) -> dict[str, Any]:
    """The machine's own scheduling stalls, measured before the load: an idle asyncio loop
    (a child process, nothing else in it) sleeping 1 ms at a time, and how late it wakes.

    A p99 latency cannot be below the stalls every process on the machine suffers: on a
    shared virtual machine a stall of 30–60 ms a few times a second is common, and it
    delays every request in flight, whatever the server does."""
    probe = (
        "import asyncio, json, sys, time\n"
        "async def main():\n"
        "    lags, end = [], time.perf_counter() + float(sys.argv[1])\n"
        "    while time.perf_counter() < end:\n"
        "        t = time.perf_counter(); await asyncio.sleep(0.001)\n"
        "        lags.append(time.perf_counter() - t - 0.001)\n"
        "    print(json.dumps(lags))\n"
        "asyncio.run(main())\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe, str(seconds)], check=True, capture_output=True
    )
    lags = sorted(json.loads(out.stdout))
    stalls = [x for x in lags if x > 0.020]
    return {"baseline_s": seconds, "stalls_over_20ms": len(stalls),
            "stall_max_ms": 1e3 * lags[-1], "stalled_share": sum(stalls) / seconds}  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--duration", type=int, default=10)
    p.add_argument("--connections", type=int, default=64)
    p.add_argument("--fleet", type=int, default=200, help="buildings whose cycle runs meanwhile")
    p.add_argument(
        "--cycle", choices=["serve", "thread", "child", "none"], default="serve",
        help="where the cycle computes: as `bldgctl serve` places a fleet of --fleet "
        "(cycle_in_child_process=auto: the child from cycle_child_min_buildings on), in a "
        "thread sharing the API's GIL, in the scheduler's child process, or no cycle",
    )  # fmt: skip
    p.add_argument(
        "--switch-interval", type=float, default=0.0,
        help="sys.setswitchinterval of the server process, s (0: serve's "
        "gil_switch_interval_s, 0.001; Python's own default is 0.005)",
    )  # fmt: skip
    p.add_argument("--client", choices=["auto", "wrk", "httpx"], default="auto")
    p.add_argument(
        "--rates", type=float, nargs="+", default=[0.0, 2000.0],
        help="one wrk run per rate, on the same server: 0 sends as fast as the server "
        "answers (saturation), R paces the connections to R requests/s in all (the latency "
        "at that load)",
    )  # fmt: skip
    p.add_argument(
        "--cycle-nice", type=int, default=10,
        help="niceness added to the cycle's thread, or to its child process (cycle_nice)",
    )  # fmt: skip
    p.add_argument(
        "--baseline", type=float, default=5.0,
        help="seconds of the machine's own stall probe before the load (0: none)",
    )  # fmt: skip
    p.add_argument("--_serve", nargs=6, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a._serve:
        url, port, mode, stats, switch, nice = a._serve
        serve(url, int(port), mode, Path(stats), float(switch), int(nice))
        return
    mode = a.cycle
    if mode == "serve":
        from service.core.settings import Settings
        from service.cycle.scheduling.scheduler import runs_in_child

        mode = "child" if runs_in_child(Settings(database_url="sqlite://"), a.fleet) else "thread"
    client = a.client
    if client == "auto":
        client = "wrk" if shutil.which("wrk") else "httpx"
        if client == "httpx":
            print("wrk is not installed (apt-get install -y wrk): falling back to asyncio+httpx")
    baseline = machine_stalls(a.baseline) if a.baseline > 0 else {}
    with tempfile.TemporaryDirectory(prefix="bldgctl-api-") as tmp:
        db, token, building = _prepare(Path(tmp), a.fleet)
        port = _free_port()
        stats = Path(tmp) / "cycles.json"
        server = subprocess.Popen(
            [sys.executable, __file__, "--_serve", db, str(port), mode, str(stats),
             str(a.switch_interval), str(a.cycle_nice)],
            env={**os.environ, "PYTHONPATH": str(ROOT)},
        )  # fmt: skip
        try:
            path = f"/v1/buildings/{building}/action"
            _wait_ready(port, token, path)
            time.sleep(2.0)  # let the cycle thread get going
            target = f"http://127.0.0.1:{port}{path}"
            results = []
            for rate in a.rates if client == "wrk" else [0.0]:
                before = len(json.loads(stats.read_text())) if stats.exists() else 0
                if client == "wrk":
                    res = run_wrk(target, token, a.duration, a.connections, rate)
                else:
                    res = run_httpx(target, token, a.duration, a.connections)
                cycles = json.loads(stats.read_text()) if stats.exists() else []
                res.update(
                    rate=rate, cycles_completed_during=len(cycles) - before,
                    cycle_s_median=sorted(cycles)[len(cycles) // 2] if cycles else None,
                )  # fmt: skip
                results.append(res)
        finally:
            server.terminate()
            server.wait(30)
        watched = stats.with_name("stalls.json")
        inside = json.loads(watched.read_text()) if watched.exists() else {"stalls": [], "gc": []}
    from service.core.settings import Settings

    serve_switch_s = Settings(database_url="sqlite://").gil_switch_interval_s
    setup = {
        **baseline, "duration_s": a.duration, "connections": a.connections, "cycle": mode,
        "switch_interval_s": a.switch_interval or serve_switch_s,
        "cycle_nice": a.cycle_nice if mode != "none" else None, "fleet": a.fleet,
        "cpus": os.cpu_count(), "load_average": os.getloadavg(),
    }  # fmt: skip
    print(json.dumps({"setup": setup, "runs": results}, indent=2))
    for res in results:
        if res["rate"] > 0:  # the latency at a given load, not the goal's own test
            ok = res["p99_ms"] <= 20
            goal = f"p99 ≤ 20 ms at an offered {res['rate']:.0f} requests/s"
        else:
            ok = res["rps"] >= 2000 and res["p99_ms"] <= 20
            goal = "goal ≥ 2000 requests/s with p99 ≤ 20 ms"
        print(
            f"{res['client']}: {res['rps']:.0f} requests/s, p50 {res['p50_ms']:.1f} ms, "
            f"p99 {res['p99_ms']:.1f} ms, {res['non_2xx']} non-2xx; cycle: {mode} "
            f"({res['cycles_completed_during']} fleet cycles of {a.fleet} buildings "
            f"meanwhile); {goal}: {'met' if ok else 'NOT met'}"
        )
    stalls = inside["stalls"]
    where = Counter(" < ".join(reversed(x["cycle_thread"][-2:])) for x in stalls)
    print(
        f"server's event loop, whole life: {len(stalls)} wake-ups over 15 ms late"
        + (f", longest {max(x['ms'] for x in stalls):.0f} ms" if stalls else "")
        + "; garbage collections over 5 ms: "
        + (
            ", ".join(
                f"gen{x['generation']} {x['ms']:.0f} ms ({x['thread']})" for x in inside["gc"]
            )
            or "none"
        )
    )
    for spot, n in where.most_common(5):
        print(f"  {n:4d} × the cycle thread at {spot}")
    if baseline:
        print(
            f"machine baseline (idle asyncio loop, {a.baseline:.0f} s before the load): "
            f"{baseline['stalls_over_20ms']} stalls over 20 ms, longest "
            f"{baseline['stall_max_ms']:.0f} ms, {100 * baseline['stalled_share']:.1f} % of the "
            "time stalled"
        )


if __name__ == "__main__":
    main()
