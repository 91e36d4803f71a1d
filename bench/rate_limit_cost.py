"""What the per-key rate limit costs the ``/action`` fast path: answers from memory with
the limit off (rate 0) and on (a rate no request meets), in-process, interleaved.

    .venv/bin/python bench/rate_limit_cost.py [--answers 5000] [--rounds 5]

Prints the best time per answer of each (µs) and their ratio (on / off), and the time of
one token bucket check alone (µs).
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
import timeit
from pathlib import Path
from typing import Any

from starlette.testclient import TestClient

from service.api.app import create_app
from service.api.rate_limit import RateLimiter
from service.core.settings import RateLimitSettings, Settings
from service.db.migrate import upgrade_url
from service.repo.keys import create_key

BUILDING = {"id": "b1", "name": "bench", "timezone": "Europe/Berlin", "p_hp_max_kw": 3.0,
            "p_bh_max_kw": 6.0}  # fmt: skip
PATH = "/v1/buildings/b1/action"


def _app(tmp: Path, rps: float) -> tuple[Any, str]:
    url = f"sqlite:///{tmp / f'rl{rps:g}.db'}"
    upgrade_url(url)
    app = create_app(Settings(database_url=url, rate_limit=RateLimitSettings(rps=rps, burst=10**9)))
    with app.state.sessionmaker() as s:
        token = create_key(s, role="operator")[1]
        s.commit()
    return app, token


async def _drive(app: Any, token: str, n: int) -> float:
    scope = {"type": "http", "method": "GET", "path": PATH, "query_string": b"",
             "headers": [(b"authorization", f"Bearer {token}".encode())]}  # fmt: skip

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b""}

    async def send(_message: Any) -> None:
        return None

    started = time.perf_counter()
    for _ in range(n):
        if not await app.fast_path.answer(scope, receive, send):
            raise RuntimeError("the fast path did not answer")
    return (time.perf_counter() - started) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--answers", type=int, default=5000)
    parser.add_argument("--rounds", type=int, default=5)
    a = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bldgctl-rl-") as tmp:
        runs: dict[str, tuple[Any, str, TestClient]] = {}
        for name, rps in (("off", 0.0), ("on", 1e9)):
            app, token = _app(Path(tmp), rps)
            client = TestClient(app)
            client.__enter__()
            headers = {"Authorization": f"Bearer {token}"}
            assert client.post("/v1/buildings", json=BUILDING, headers=headers).status_code == 201
            runs[name] = (app, token, client)
        best: dict[str, float] = {}
        for _ in range(a.rounds):
            for name, (app, token, client) in runs.items():
                # Fill the caches again (answers live BLDGCTL_ACTION_CACHE_TTL_S).
                client.get(PATH, headers={"Authorization": f"Bearer {token}"})
                t = asyncio.run(_drive(app, token, a.answers))
                best[name] = min(best.get(name, t), t)
        for app, _, client in runs.values():
            client.__exit__(None, None, None)
            app.state.engine.dispose()
    print(f"fast path per answer: limit off {best['off'] * 1e6:.1f} µs, "
          f"on {best['on'] * 1e6:.1f} µs, ratio {best['on'] / best['off']:.3f}")  # fmt: skip
    limiter = RateLimiter(1e9, 10**9)
    n = 200_000
    take = min(timeit.repeat(lambda: limiter.take("key"), number=n, repeat=5)) / n
    print(f"one token bucket check: {take * 1e6:.2f} µs")


if __name__ == "__main__":
    main()
