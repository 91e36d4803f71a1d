"""The in-process /action cache: hits, expiry, invalidation, and never a different answer.

The reference for "the same answer" is the uncached route (``?at=`` always reads the
database), asked at the same instant as the cached one.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.units import HOUR_S
from service.api.action_cache import ActionCache, CachedAction
from service.core.clock import ManualClock
from service.plan_events import notify_plans_changed
from service.repo.home import add_away
from service.repo.plans import PlanStep, save_plan
from tests.helpers.api import BUILDING, auth

URL = "/v1/buildings/house-1/action"
H0 = 1_705_298_400  # 2024-01-15 06:00 UTC: a whole hour
# Asia/Kolkata is UTC+5:30: its local hours, and so the comfort schedule, turn at :30 UTC.
SCHEDULE = [17.0 + 0.5 * k for k in range(24)]  # whole steps of BLDGCTL_SETPOINT_STEP_C


def iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


class FakeMonotonic:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def clock(app: FastAPI) -> ManualClock:
    c = ManualClock(H0 + 60)
    app.state.clock = c
    return c


@pytest.fixture
def mono(app: FastAPI) -> FakeMonotonic:
    """The action cache on a wall time the test moves (TTL 5 s)."""
    m = FakeMonotonic()
    app.state.action_cache = ActionCache(ttl_s=5.0, max_entries=64, monotonic=m)
    app.state.action_cache.listen()
    return m


@pytest.fixture
def house(
    client: TestClient, operator_key: str, clock: ManualClock, mono: FakeMonotonic
) -> dict[str, str]:
    body = {**BUILDING, "timezone": "Asia/Kolkata", "comfort_schedule_c": SCHEDULE}
    r = client.post("/v1/buildings", json=body, headers=auth(operator_key))
    assert r.status_code == 201, r.text
    return auth(operator_key)


def _plan(app: FastAPI, hour: int, setpoint: float, generated: int, notify: bool = True) -> None:
    with app.state.sessionmaker() as s:
        save_plan(
            s, building_id="house-1", hour_ts=hour, source="mpc", setpoint_c=setpoint,
            p_hp_kw=1.0, p_bh_kw=0.0,
            steps=[PlanStep(hour + k * HOUR_S, 1.0, 0.0, setpoint) for k in range(24)],
            reason="mpc plan", generated_ts=generated, param_version=None,
        )  # fmt: skip
        s.commit()
    if notify:
        notify_plans_changed(["house-1"])


def test_cached_answer_equals_uncached_over_two_simulated_hours(
    client: TestClient, app: FastAPI, house: dict[str, str], clock: ManualClock,
    mono: FakeMonotonic,
) -> None:  # fmt: skip
    """Holds and away periods that start and end inside the hour, a zone whose local
    hour turns at :30, plans written meanwhile: cached == uncached at every instant."""
    events: dict[int, Callable[[], Any]] = {
        H0 + 120: lambda: _plan(app, H0, 20.0, H0 + 120),
        H0 + 700: lambda: client.post(
            "/v1/buildings/house-1/hold",
            headers=house,
            json={"setpoint_c": 23.5, "end": iso(H0 + 1500)},
        ),
        H0 + 900: lambda: client.post(
            "/v1/buildings/house-1/away",
            headers=house,
            json={"start": iso(H0 + 2400), "end": iso(H0 + HOUR_S + 1234), "setpoint_c": 16.5},
        ),
        H0 + HOUR_S + 150: lambda: _plan(app, H0 + HOUR_S, 19.0, H0 + HOUR_S + 150),
    }
    edges = {
        H0 + d + e for d in (1500, 1800, 2400, HOUR_S + 1234, HOUR_S + 1800) for e in (-1, 0, 1)
    }
    sources: set[str] = set()
    instants = sorted(set(range(H0 + 60, H0 + 2 * HOUR_S + 30, 41)) | edges | set(events))
    etags: set[str] = set()
    first_hour: dict[int, float] = {}  # instant → fallback_schedule[0] setpoint
    for now in instants:
        clock.set(now)
        mono.t += 0.3  # entries live 5 s of wall time: about 16 instants
        if now in events:
            out = events[now]()
            assert out is None or out.status_code == 201, out.text
        cached = client.get(URL, headers=house)
        uncached = client.get(URL, headers=house, params={"at": iso(now)})
        assert cached.status_code == uncached.status_code == 200
        assert cached.json() == uncached.json(), iso(now)
        assert cached.headers["etag"] == uncached.headers["etag"]
        etags.add(cached.headers["etag"])
        sources.add(cached.json()["source"])
        first_hour[now] = cached.json()["fallback_schedule"][0]["setpoint_c"]
    cache: ActionCache = app.state.action_cache
    assert cache.hits > len(instants) // 2  # it did serve from memory
    # Every situation did occur: the hour's own plan, hold, away, the :30 turn of the
    # local hour (06:29 UTC is 11:59 in Kolkata, 06:30 is 12:00).
    assert {"fallback", "mpc", "hold"} <= sources and len(etags) >= 6
    assert first_hour[H0 + 1799] == SCHEDULE[11] and first_hour[H0 + 1800] == SCHEDULE[12]
    assert first_hour[H0 + 2400] == 16.5 and first_hour[H0 + 1499] == 23.5


def test_a_write_without_notice_is_served_until_the_ttl(
    client: TestClient, app: FastAPI, house: dict[str, str], clock: ManualClock,
    mono: FakeMonotonic,
) -> None:  # fmt: skip
    """As a replica's write: not heard in this process, seen once the entry expires."""
    first = client.get(URL, headers=house).json()
    assert first["source"] == "fallback"
    _plan(app, H0, 21.0, H0 + 30, notify=False)
    mono.t += 4.9
    assert client.get(URL, headers=house).json() == first  # cached (the TTL is 5 s)
    mono.t += 0.2
    assert client.get(URL, headers=house).json()["source"] == "mpc"


def test_plan_hold_and_prices_invalidate_at_once(
    client: TestClient, app: FastAPI, house: dict[str, str], clock: ManualClock
) -> None:
    assert client.get(URL, headers=house).json()["source"] == "fallback"
    _plan(app, H0, 21.0, H0 + 30)  # notifies, as the cycle does
    assert client.get(URL, headers=house).json()["setpoint_c"] == 21.0
    r = client.post("/v1/buildings/house-1/hold", headers=house,
                    json={"setpoint_c": 24.0, "end": iso(H0 + 1200)})  # fmt: skip
    assert r.status_code == 201, r.text
    held = client.get(URL, headers=house).json()
    assert held["source"] == "hold" and held["setpoint_c"] == 24.0
    assert client.delete("/v1/buildings/house-1/hold", headers=house).status_code == 204
    assert client.get(URL, headers=house).json()["source"] == "mpc"
    # Prices do not enter the served action, but a price post drops the entry: a plan
    # written unheard before it is served right after it.
    _plan(app, H0, 22.0, H0 + 40, notify=False)
    assert client.get(URL, headers=house).json()["setpoint_c"] == 21.0  # still cached
    r = client.post("/v1/buildings/house-1/prices", headers=house,
                    json={"hours": [{"ts": iso(H0 + HOUR_S), "usd_per_kwh": 0.3}]})  # fmt: skip
    assert r.status_code == 200, r.text
    assert client.get(URL, headers=house).json()["setpoint_c"] == 22.0


def test_away_in_this_process_applies_at_once_even_written_by_the_repository(
    client: TestClient, app: FastAPI, house: dict[str, str], clock: ManualClock
) -> None:
    before = client.get(URL, headers=house).json()
    with app.state.sessionmaker() as s:
        add_away(s, building_id="house-1", setpoint_c=17.0, start_ts=H0, end_ts=H0 + 5 * HOUR_S,
                 actor="test", now_ts=H0)  # fmt: skip
        s.commit()
    notify_plans_changed(["house-1"])
    after = client.get(URL, headers=house).json()
    assert before["setpoint_c"] != 17.0 and after["setpoint_c"] == 17.0


def test_hour_boundary_is_a_new_entry(
    client: TestClient, app: FastAPI, house: dict[str, str], clock: ManualClock
) -> None:
    a = client.get(URL, headers=house).json()
    clock.set(H0 + HOUR_S)  # no wall time passes: only the hour changes
    b = client.get(URL, headers=house).json()
    assert a["valid_from"] == iso(H0) and b["valid_from"] == iso(H0 + HOUR_S)


def test_304_from_the_cache(client: TestClient, house: dict[str, str], app: FastAPI) -> None:
    first = client.get(URL, headers=house)
    etag = first.headers["etag"]
    again = client.get(URL, headers={**house, "If-None-Match": etag})
    assert again.status_code == 304 and again.content == b""
    assert again.headers["etag"] == etag and again.headers["vary"] == "Authorization"
    assert "must-revalidate" in again.headers["cache-control"]
    assert app.state.action_cache.hits >= 1


def test_unknown_building_is_404_and_not_cached(
    client: TestClient, house: dict[str, str], app: FastAPI
) -> None:
    for _ in range(2):
        r = client.get("/v1/buildings/nope/action", headers=house)
        assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert len(app.state.action_cache) == 0


def test_a_second_building_ends_the_short_path_at_once(
    client: TestClient, house: dict[str, str]
) -> None:
    assert client.get("/action", headers=house).status_code == 200
    r = client.post("/v1/buildings", json={**BUILDING, "id": "house-2"}, headers=house)
    assert r.status_code == 201
    gone = client.get("/action", headers=house)
    assert gone.status_code == 404 and "it has 2" in gone.json()["detail"]


def _value(tag: str, lo: int = 0, hi: int = 10**10) -> CachedAction:
    return CachedAction(body=tag.encode(), etag=f'"{tag}"', source="mpc", lo_ts=lo, hi_ts=hi)


def test_bounded_lru() -> None:
    cache = ActionCache(ttl_s=60, max_entries=3)
    for k in range(5):
        assert cache.put((f"b{k}", H0, 3), _value(str(k)), cache.generation())
    assert len(cache) == 3
    assert cache.get("b0", 3, H0) is None and cache.get("b4", 3, H0) is not None
    assert cache.get("b2", 3, H0) is not None  # now the most recent: b3 goes next
    cache.put(("b5", H0, 3), _value("5"), cache.generation())
    assert cache.get("b3", 3, H0) is None and cache.get("b2", 3, H0) is not None


def test_span_and_ttl_limit_a_hit() -> None:
    mono = FakeMonotonic()
    cache = ActionCache(ttl_s=5, max_entries=8, monotonic=mono)
    cache.put(("b", H0, 3), _value("x", H0 + 100, H0 + 200), cache.generation())
    assert cache.get("b", 3, H0 + 99) is None and cache.get("b", 3, H0 + 200) is None
    assert cache.get("b", 3, H0 + 150) is not None and cache.get("b", 2, H0 + 150) is None
    mono.t += 5.0
    assert cache.get("b", 3, H0 + 150) is None


def test_concurrent_misses_load_once_and_a_load_overtaken_by_a_change_is_not_kept() -> None:
    cache = ActionCache(ttl_s=60, max_entries=8)
    calls: list[int] = []
    gate = threading.Event()

    def load() -> CachedAction:
        calls.append(1)
        gate.wait(5)
        return _value("v")

    async def many() -> list[CachedAction]:
        tasks = [asyncio.create_task(cache.get_or_load("b", 3, H0, load)) for _ in range(20)]
        await asyncio.sleep(0.05)
        gate.set()
        return await asyncio.gather(*tasks)

    results = asyncio.run(many())
    assert len(calls) == 1 and all(r.body == b"v" for r in results)
    assert cache.get("b", 3, H0) is not None

    def load_during_a_write() -> CachedAction:
        notify_plans_changed(["c"])  # committed while this load read the database
        return _value("stale")

    cache.listen()
    value = asyncio.run(cache.get_or_load("c", 3, H0, load_during_a_write))
    assert value.body == b"stale"  # the request concurrent with the write gets it …
    assert cache.get("c", 3, H0) is None  # … but it is not kept for later ones


def test_a_failed_load_reaches_every_waiter_and_is_not_cached() -> None:
    cache = ActionCache(ttl_s=60, max_entries=8)
    gate = threading.Event()

    def load() -> CachedAction:
        gate.wait(5)
        raise LookupError("gone")

    async def many() -> list[BaseException | CachedAction]:
        tasks = [asyncio.create_task(cache.get_or_load("b", 3, H0, load)) for _ in range(5)]
        await asyncio.sleep(0.05)
        gate.set()
        return await asyncio.gather(*tasks, return_exceptions=True)

    results = asyncio.run(many())
    assert all(isinstance(r, LookupError) for r in results) and len(cache) == 0


def test_ttl_zero_disables_it() -> None:
    cache = ActionCache(ttl_s=0, max_entries=8)
    assert not cache.put(("b", H0, 3), _value("x"), cache.generation())
    assert cache.get("b", 3, H0) is None
    with pytest.raises(ValueError, match="ttl_s"):
        ActionCache(ttl_s=-1, max_entries=8)


def test_a_notice_reloads_this_hours_entry_in_the_writers_thread(
    client: TestClient, app: FastAPI, operator_key: str, clock: ManualClock
) -> None:
    """The app's own cache: after a plan write the gateways do not miss (and wait)."""
    r = client.post("/v1/buildings", json=BUILDING, headers=auth(operator_key))
    assert r.status_code == 201
    gw = auth(operator_key)
    cache: ActionCache = app.state.action_cache
    assert client.get(URL, headers=gw).json()["source"] == "fallback"
    misses = cache.misses
    _plan(app, H0, 20.5, H0 + 30)  # notifies: the entry is read again here
    body = client.get(URL, headers=gw).json()
    assert body["source"] == "mpc" and body["setpoint_c"] == 20.5
    assert cache.misses == misses  # served from memory, already the new answer
    assert body == client.get(URL, headers=gw, params={"at": iso(H0 + 60)}).json()
    # Only the building's newest entry is read again; it is stored under the hour now.
    clock.set(H0 + HOUR_S + 10)
    client.get(URL, headers=gw)
    clock.set(H0 + 70)
    _plan(app, H0 + HOUR_S, 19.0, H0 + HOUR_S + 5)
    assert cache.get("house-1", 3, H0 + HOUR_S + 10) is None
    assert cache.get("house-1", 3, H0 + 70) is not None and len(cache) == 1


def test_a_failed_reload_drops_the_entry() -> None:
    def broken(building_id: str, carry: int) -> CachedAction:
        raise LookupError("the database went away")

    cache = ActionCache(ttl_s=60, max_entries=8, reload=broken)
    cache.put(("b", H0, 3), _value("x"), cache.generation())
    cache.invalidate(["b"])
    assert cache.get("b", 3, H0 + 5) is None and len(cache) == 0


@pytest.mark.parametrize(
    ("zone", "hour"),
    [
        ("Australia/Lord_Howe", 1_728_140_400),  # 2024-10-05 15:00 UTC: +10:30 → +11 at :30
        ("Asia/Kathmandu", H0),  # +5:45: the local hour turns at :15 UTC
        ("America/New_York", 1_710_054_000),  # 2024-03-10 07:00 UTC: spring forward
        # 2010-03-14 03:00 UTC: -3:30 → -2:30 at 00:01 local, 03:31 UTC (not a local hour)
        ("America/St_Johns", 1_268_535_600),
    ],
)
def test_constant_span_against_the_schedule_second_by_second(zone: str, hour: int) -> None:
    """Independent reference: the comfort setpoint and the override in force, evaluated at
    every 20 s of the hour, never change inside the span computed at any instant."""
    from service.actions import comfort_setpoint_c, constant_span
    from service.db.models import Building
    from service.repo.home import Overrides

    b = Building(id="x", timezone=zone, comfort_schedule_c=SCHEDULE)
    ov = Overrides(
        holds=((hour + 1000, hour + 1300, 22.0),), away=((hour + 3000, hour + 9000, 15.0),)
    )

    def state(t: int) -> tuple[float, float]:
        return comfort_setpoint_c(b, t), ov.target_at(t, -1.0)[0]

    grid = list(range(hour, hour + HOUR_S, 20))
    for at in grid:
        lo, hi = constant_span(b, ov, at)
        assert hour <= lo <= at < hi <= hour + HOUR_S
        for t in [*range(lo, hi, 20), hi - 1]:
            assert state(t) == state(at), (zone, at, t)
    changes = [t for t in grid[1:] if state(t) != state(t - 20)]
    assert changes  # the hour does hold changes: the spans were put to the test


async def _settled(cache: ActionCache) -> None:
    for _ in range(500):
        if not len(cache.refreshes):
            return
        await asyncio.sleep(0.002)
    raise AssertionError("the background reload did not finish")


def test_a_hit_late_in_its_life_reloads_it_ahead_of_expiry() -> None:
    """Refresh-ahead: served fresh meanwhile, renewed before it expires, one reload for
    many hits, and nothing older than the TTL is ever served."""
    mono = FakeMonotonic()
    reloads: list[str] = []

    def reload(building_id: str, carry: int) -> CachedAction:
        reloads.append(building_id)
        return _value(f"v{len(reloads)}", H0, H0 + HOUR_S)

    cache = ActionCache(ttl_s=10, max_entries=8, monotonic=mono, reload=reload)

    async def go() -> None:
        cache.put(("b", H0, 3), _value("v0", H0, H0 + HOUR_S), cache.generation())
        mono.t += 7.0  # before 3/4 of the TTL: a plain hit
        assert (
            cache.get("b", 3, H0 + 5) == _value("v0", H0, H0 + HOUR_S)
            and cache.refreshes.started == 0
        )
        mono.t += 1.0
        for _ in range(5):  # late in its life: still served, and reloaded once
            assert cache.get("b", 3, H0 + 5) == _value("v0", H0, H0 + HOUR_S)
        assert cache.refreshes.started == 1
        await _settled(cache)
        assert reloads == ["b"]
        mono.t += 9.0  # past the old entry's expiry: the reloaded one lives on
        assert cache.get("b", 3, H0 + 5) == _value("v1", H0, H0 + HOUR_S)
        assert cache.refreshes.started == 2  # itself late in its life by now
        await _settled(cache)

    asyncio.run(go())
    # No event loop in this thread (a sync route's worker): nothing starts, it expires.
    mono.t += 8.0
    assert cache.get("b", 3, H0 + 5) == _value("v2", H0, H0 + HOUR_S)
    assert cache.refreshes.started == 2
    mono.t += 2.0
    assert cache.get("b", 3, H0 + 5) is None


def test_a_failed_reload_ahead_leaves_the_entry_to_expire() -> None:
    mono = FakeMonotonic()

    def broken(building_id: str, carry: int) -> CachedAction:
        raise LookupError("the database went away")

    cache = ActionCache(ttl_s=10, max_entries=8, monotonic=mono, reload=broken)

    async def go() -> None:
        cache.put(("b", H0, 3), _value("v0", H0, H0 + HOUR_S), cache.generation())
        mono.t += 8.0
        assert cache.get("b", 3, H0 + 5) == _value("v0", H0, H0 + HOUR_S)
        await _settled(cache)
        assert cache.refreshes.started == 1
        assert cache.get("b", 3, H0 + 5) == _value("v0", H0, H0 + HOUR_S)  # still fresh: kept
        mono.t += 2.0
        assert cache.get("b", 3, H0 + 5) is None

    asyncio.run(go())


class _Gated:
    """A reload whose n-th call returns ``values[n]`` once ``gates[n]`` is set."""

    def __init__(self, *values: str) -> None:
        self.values = values
        self.gates = [threading.Event() for _ in values]
        self.entered = [threading.Event() for _ in values]
        self.calls = 0
        self._lock = threading.Lock()

    def __call__(self, building_id: str, carry: int) -> CachedAction:
        with self._lock:
            n, self.calls = self.calls, self.calls + 1
        self.entered[n].set()
        assert self.gates[n].wait(5)
        return _value(self.values[n], H0, H0 + HOUR_S)


def test_a_refresh_landing_during_a_notices_reload_leaves_the_entry_to_it() -> None:
    """The notice's reload, not the older refresh, decides the entry: it is never
    dropped in between (every poller would then wait for a load), and the refresh's
    answer, read before the notice, is not kept."""
    mono = FakeMonotonic()
    reload = _Gated("ahead", "notice")
    cache = ActionCache(ttl_s=10, max_entries=8, monotonic=mono, reload=reload)

    async def go() -> None:
        cache.put(("b", H0, 3), _value("v0", H0, H0 + HOUR_S), cache.generation())
        mono.t += 8.0
        assert cache.get("b", 3, H0 + 5) == _value("v0", H0, H0 + HOUR_S)  # starts the refresh
        assert await asyncio.to_thread(reload.entered[0].wait, 5)
        notice = threading.Thread(target=cache.invalidate, args=(["b"],))
        notice.start()
        assert await asyncio.to_thread(reload.entered[1].wait, 5)
        reload.gates[0].set()  # the refresh lands while the notice is still reading
        await _settled(cache)
        assert cache.get("b", 3, H0 + 5) == _value("v0", H0, H0 + HOUR_S)  # still served
        reload.gates[1].set()
        await asyncio.to_thread(notice.join, 5)
        assert cache.get("b", 3, H0 + 5) == _value("notice", H0, H0 + HOUR_S)

    asyncio.run(go())


def test_overlapping_notices_never_serve_an_answer_older_than_the_first() -> None:
    """Two writers' notices overlap: once the first returns, the answer read before it
    is gone; the later notice's answer stays, whichever reload lands last."""
    reload = _Gated("first", "second")
    cache = ActionCache(ttl_s=60, max_entries=8, reload=reload)
    cache.put(("b", H0, 3), _value("v0", H0, H0 + HOUR_S), cache.generation())
    first = threading.Thread(target=cache.invalidate, args=(["b"],))
    first.start()
    assert reload.entered[0].wait(5)
    second = threading.Thread(target=cache.invalidate, args=(["b"],))
    second.start()
    assert reload.entered[1].wait(5)
    reload.gates[0].set()
    first.join(5)
    # The first writer has returned: its own read (after its commit) is served until the
    # second writer's read lands, never v0.
    assert cache.get("b", 3, H0 + 5) == _value("first", H0, H0 + HOUR_S)
    reload.gates[1].set()
    second.join(5)
    assert cache.get("b", 3, H0 + 5) == _value("second", H0, H0 + HOUR_S)


def test_a_notice_for_another_building_does_not_discard_a_refresh() -> None:
    mono = FakeMonotonic()
    reload = _Gated("ahead")
    cache = ActionCache(ttl_s=10, max_entries=8, monotonic=mono, reload=reload)

    async def go() -> None:
        cache.put(("b", H0, 3), _value("v0", H0, H0 + HOUR_S), cache.generation())
        mono.t += 8.0
        cache.get("b", 3, H0 + 5)
        assert await asyncio.to_thread(reload.entered[0].wait, 5)
        cache.invalidate(["other"])
        reload.gates[0].set()
        await _settled(cache)
        assert cache.get("b", 3, H0 + 5) == _value("ahead", H0, H0 + HOUR_S)

    asyncio.run(go())
