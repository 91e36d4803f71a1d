"""Telemetry ingest throughput: a year of 5-minute CSV (105 120 rows) posted in one request
and in 12-sample requests, to the app in-process (httpx ASGI transport, no network), on a
fresh SQLite database (or BLDGCTL_BENCH_DATABASE_URL).

    .venv/bin/python bench/ingest.py [--days 365] [--small-requests N]

Prints accepted rows per second for each mode; the bulk goal is ≥ 50 000 rows/s on SQLite.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx

from service.api.app import create_app
from service.core.settings import RateLimitSettings, Settings
from service.db.migrate import upgrade_url
from service.db.session import make_sessionmaker
from service.repo.buildings import create_building
from service.repo.keys import create_key

HEADER = "ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw"


def year_rows(start: int, n: int) -> list[str]:
    """n synthetic 5-minute rows from ``start`` (plausible, smooth daily cycles)."""
    rows = []
    for k in range(n):
        ts = start + 300 * k
        day = (ts % 86400) / 86400
        t_out = 5.0 + 8.0 * math.sin(2 * math.pi * (day - 0.375))
        q = max(0.0, 600.0 * math.sin(math.pi * (day - 0.25) / 0.5)) if 0.25 < day < 0.75 else 0.0
        iso = datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        rows.append(f"{iso},{20.5 + 0.5 * math.sin(k / 50):.3f},{t_out:.2f},{q:.1f},1.25,0.0")
    return rows


def setup(url: str) -> tuple[httpx.AsyncClient, str, object]:
    upgrade_url(url)
    # rate_limit_rps=0: the benchmark's one key posts far past any per-key rate limit.
    app = create_app(
        Settings(
            database_url=url, max_body_bytes=64 * 1024 * 1024, rate_limit=RateLimitSettings(rps=0)
        )
    )
    with make_sessionmaker(app.state.engine)() as s:
        create_building(s, building_id="bench", name="Bench", timezone="UTC", p_hp_max_kw=5,
                        p_bh_max_kw=6)  # fmt: skip
        _, token = create_key(s, role="gateway", building_id="bench")
        s.commit()
    transport = httpx.ASGITransport(app=app)
    client = httpx.AsyncClient(transport=transport, base_url="http://bench")
    return client, token, app


async def post(client: httpx.AsyncClient, token: str, rows: list[str]) -> int:
    body = (HEADER + "\n" + "\n".join(rows) + "\n").encode()
    r = await client.post(
        "/v1/buildings/bench/telemetry", content=body,
        headers={"Authorization": f"Bearer {token}", "Content-Type": "text/csv"},
    )  # fmt: skip
    r.raise_for_status()
    return int(r.json()["accepted"])


async def run(url: str, rows: list[str], chunk: int, limit: int | None) -> tuple[int, float]:
    client, token, app = setup(url)
    chunks = [rows[i : i + chunk] for i in range(0, len(rows), chunk)][:limit]
    started = time.perf_counter()
    accepted = 0
    for part in chunks:
        accepted += await post(client, token, part)
    elapsed = time.perf_counter() - started
    await client.aclose()
    app.state.engine.dispose()  # type: ignore[attr-defined]
    return accepted, elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--days", type=int, default=365)
    parser.add_argument(
        "--small-requests", type=int, default=None,
        help="Post only the first N 12-sample requests (default: all of them).",
    )  # fmt: skip
    args = parser.parse_args()
    n = args.days * 288
    start = (int(time.time()) // 86400 - args.days - 1) * 86400
    rows = year_rows(start, n)
    with tempfile.TemporaryDirectory() as tmp:
        base = os.environ.get("BLDGCTL_BENCH_DATABASE_URL")
        for label, chunk, limit in (
            ("one request", n, None),
            ("12-sample requests", 12, args.small_requests),
        ):
            url = base or f"sqlite:///{Path(tmp) / f'bench-{chunk}.db'}"
            accepted, elapsed = asyncio.run(run(url, rows, chunk, limit))
            print(f"{label:>20}: {accepted:7d} rows accepted in {elapsed:7.2f} s = "
                  f"{accepted / elapsed:9.0f} rows/s")  # fmt: skip


if __name__ == "__main__":
    main()
