"""The per-key rate limit (issue #18, item 5): a token bucket per API key.

A gateway polling ``/action`` every 60 s and posting telemetry every 5 minutes never
meets it; a burst of a few hundred requests in a second from one key does, on the fast
path and through the app alike, and is answered 429 problem+json with ``Retry-After``;
other keys are not affected; a rate of 0 turns it off.
"""

from __future__ import annotations

import time
from typing import Any

import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from service.api.app import create_app
from service.api.rate_limit import RateLimiter
from service.core.settings import RateLimitSettings, Settings
from service.repo.keys import create_key
from tests.helpers.api import BUILDING, auth

B = "/v1/buildings/house-1"


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_a_gateways_cadence_never_meets_the_default_limit() -> None:
    fields = RateLimitSettings.model_fields  # the defaults (the suite's environment turns it off)
    rps, burst = fields["rps"].default, fields["burst"].default
    assert rps > 0
    clock = FakeClock()
    limiter = RateLimiter(rps, burst, clock=clock)
    for second in range(0, 7 * 24 * 3600, 60):  # a week: a poll a minute, a post each 5
        clock.t = 1000.0 + second
        assert limiter.take("gw") == 0.0
        if second % 300 == 0:
            assert limiter.take("gw") == 0.0
            assert limiter.take("gw") == 0.0  # a forecast post too


def test_bucket_refills_at_the_rate() -> None:
    clock = FakeClock()
    limiter = RateLimiter(2.0, 5, clock=clock)
    assert [limiter.take("k") for _ in range(5)] == [0.0] * 5
    wait = limiter.take("k")
    assert wait == pytest.approx(0.5)
    assert limiter.take("other") == 0.0  # buckets are per key
    clock.t += 0.5
    assert limiter.take("k") == 0.0 and limiter.take("k") > 0
    assert RateLimiter(0.0, 1, clock=clock).take("k") == 0.0  # rate 0: off


def _app(tmp_path: Any, sqlite_template: Any, **settings: Any) -> tuple[FastAPI, str]:
    import shutil

    db = tmp_path / "rl.db"
    shutil.copyfile(sqlite_template, db)
    app = create_app(Settings(database_url=f"sqlite:///{db}", **settings))
    with app.state.sessionmaker() as s:
        token = create_key(s, role="operator")[1]
        s.commit()
    return app, token


@pytest.mark.parametrize("path", [f"{B}/action", B, f"{B}/away"])
def test_a_burst_of_hundreds_from_one_key_is_429(
    tmp_path: Any, sqlite_template: Any, path: str
) -> None:
    app, token = _app(tmp_path, sqlite_template, rate_limit=RateLimitSettings(rps=5.0, burst=50))
    with TestClient(app) as client:
        operator = auth(token)
        assert client.post("/v1/buildings", json=BUILDING, headers=operator).status_code == 201
        with app.state.sessionmaker() as s:
            gateway = auth(create_key(s, role="gateway", building_id="house-1")[1])
            s.commit()
        started = time.monotonic()
        statuses = [client.get(path, headers=operator).status_code for _ in range(300)]
        elapsed = time.monotonic() - started
        # The burst less the one token the POST above took, and what refilled meanwhile.
        allowed = 49 + 5.0 * elapsed + 1
        ok = sum(s == 200 for s in statuses)
        assert 49 <= ok <= allowed, (ok, elapsed)
        assert statuses.count(429) == 300 - ok
        refused = client.get(path, headers=operator)
        assert refused.status_code == 429
        assert refused.headers["content-type"] == "application/problem+json"
        assert int(refused.headers["retry-after"]) >= 1
        assert refused.json()["type"].endswith("rate-limited")
        # Another key (the gateway's) is not affected.
        if path.endswith("/action"):  # most of the burst was answered by the fast path
            fast = app.state.metrics.registry.get_sample_value("bldgctl_action_fast_answers_total")
            assert fast is not None and fast >= 40
            assert client.get(path, headers=gateway).status_code == 200
        assert client.get("/healthz").status_code == 200
        app.state.engine.dispose()


def test_rate_zero_turns_it_off(tmp_path: Any, sqlite_template: Any) -> None:
    app, token = _app(tmp_path, sqlite_template, rate_limit=RateLimitSettings(rps=0, burst=1))
    with TestClient(app) as client:
        assert client.post("/v1/buildings", json=BUILDING, headers=auth(token)).status_code == 201
        statuses = {client.get(f"{B}/action", headers=auth(token)).status_code for _ in range(50)}
        assert statuses == {200}
    app.state.engine.dispose()


def test_buckets_are_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("service.api.rate_limit.MAX_BUCKETS", 10)
    clock = FakeClock()
    limiter = RateLimiter(1.0, 2, clock=clock)
    for k in range(25):
        limiter.take(f"key-{k}")
        clock.t += 5.0  # earlier buckets are full again: the ones dropped first
    assert len(limiter._buckets) <= 10
    assert limiter.take("key-24") == 0.0
