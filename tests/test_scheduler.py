"""The hourly scheduler: catch-up in order, never an hour twice (also across a restart),
the polling thread under a manual clock, the cron job on the wall clock, and /readyz.

The buildings have no telemetry, so every cycle is a quick fallback: what is tested here
is which hours run, and in what order.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
from apscheduler.triggers.cron import CronTrigger
from sqlalchemy.orm import Session, sessionmaker
from starlette.testclient import TestClient

from controller.units import HOUR_S
from service.api.app import create_app
from service.api.scheduler_hook import scheduler_hook
from service.core.clock import ManualClock, SystemClock
from service.core.settings import CycleSettings, Settings
from service.cycle.scheduling.scheduler import JOB_ID, HourlyScheduler
from service.db.engine import make_engine
from service.db.session import make_sessionmaker
from tests.helpers.cycle import new_building, runs

T = 1_700_000_000 // HOUR_S * HOUR_S


@pytest.fixture
def factory(db_url: str) -> Iterator[sessionmaker[Session]]:
    engine = make_engine(db_url)
    f = make_sessionmaker(engine)
    new_building(f, "a")
    new_building(f, "b")
    yield f
    engine.dispose()


def test_catch_up_runs_missed_hours_in_order_and_never_twice(
    factory: sessionmaker[Session], db_url: str
) -> None:
    clock = ManualClock(T + 5 * HOUR_S + 180)
    sched = HourlyScheduler(factory, Settings(database_url=db_url), clock, catch_up_hours=3)
    done = sched.run_pending()
    assert [(o.hour_ts, o.building_id) for o in done] == [
        (T + k * HOUR_S, b) for k in (3, 4, 5) for b in ("a", "b")
    ]
    assert all(o.source == "fallback" for o in done)
    assert sched.run_pending() == []  # nothing is due twice
    clock.set(T + 6 * HOUR_S + 60)  # before :02 the new hour is not due yet
    assert sched.run_pending() == []
    clock.set(T + 6 * HOUR_S + 120)
    assert [(o.hour_ts, o.building_id) for o in sched.run_pending()] == [
        (T + 6 * HOUR_S, "a"),
        (T + 6 * HOUR_S, "b"),
    ]
    # A restart after two hours down: a second scheduler on the same database runs only
    # the hours without a recorded run.
    clock.set(T + 8 * HOUR_S + 150)
    again = HourlyScheduler(factory, Settings(database_url=db_url), clock, catch_up_hours=4)
    assert [(o.hour_ts, o.building_id) for o in again.run_pending()] == [
        (T + k * HOUR_S, b) for k in (7, 8) for b in ("a", "b")
    ]
    assert runs(factory) == [(b, T + k * HOUR_S) for k in range(3, 9) for b in ("a", "b")]


def _wait(condition: Callable[[], bool], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def test_the_polling_thread_runs_each_newly_due_hour(
    factory: sessionmaker[Session], db_url: str
) -> None:
    clock = ManualClock(T + 120)
    settings = Settings(database_url=db_url)
    sched = HourlyScheduler(factory, settings, clock, catch_up_hours=1, poll_s=0.02)
    sched.start()
    try:
        assert sched.running
        _wait(lambda: len(runs(factory)) == 2)
        clock.advance(HOUR_S)
        _wait(lambda: len(runs(factory)) == 4)
        time.sleep(0.2)  # several more polls in the same hour run nothing
        assert runs(factory) == [(b, T + k * HOUR_S) for k in (0, 1) for b in ("a", "b")]
    finally:
        sched.shutdown()
    assert not sched.running


def test_on_the_wall_clock_a_cron_job_fires_at_the_minute(
    factory: sessionmaker[Session], db_url: str
) -> None:
    settings = Settings(database_url=db_url, cycle=CycleSettings(misfire_grace_s=300))
    sched = HourlyScheduler(factory, settings, SystemClock(), minute=7, catch_up_hours=0)
    assert isinstance(sched.trigger, CronTrigger)
    assert str(sched.trigger.fields[sched.trigger.FIELD_NAMES.index("minute")]) == "7"
    sched.start()
    try:
        job = sched._scheduler.get_job(JOB_ID)
        assert job is not None
        assert (job.coalesce, job.max_instances, job.misfire_grace_time) == (True, 1, 300)
        _wait(lambda: len(runs(factory)) == 2)  # the start-up run: the current hour
    finally:
        sched.shutdown()


def test_the_lifespan_hook_runs_the_scheduler_and_readyz_reports_it(db_url: str) -> None:
    clock = ManualClock(T + 120)
    app = create_app(Settings(database_url=db_url), clock=clock, lifespan_hooks=[scheduler_hook()])
    try:
        with TestClient(app) as client:
            assert app.state.scheduler.clock is clock and app.state.scheduler.running
            body = client.get("/readyz").json()
            assert body["ready"] and body["checks"]["scheduler"] == "running"
        assert not app.state.scheduler.running
    finally:
        app.state.engine.dispose()
    disabled = create_app(
        Settings(database_url=db_url, cycle=CycleSettings(scheduler_enabled=False)),
        lifespan_hooks=[scheduler_hook()],
    )
    try:
        with TestClient(disabled) as client:
            assert client.get("/readyz").json()["checks"]["scheduler"] == "not configured"
    finally:
        disabled.state.engine.dispose()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness: Linux")
def test_the_scheduler_thread_runs_cycles_below_the_api_priority(
    factory: sessionmaker[Session], db_url: str
) -> None:
    """cycle_nice lowers the scheduler's own thread; the caller's thread is untouched."""
    seen: list[int] = []
    sched = HourlyScheduler(
        factory, Settings(database_url=db_url, cycle=CycleSettings(nice=7)), ManualClock(T + 120),
        catch_up_hours=1, poll_s=0.02,
    )  # fmt: skip
    run = sched.run_pending

    def spy() -> list[Any]:
        seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return run()

    sched.run_pending = spy  # type: ignore[method-assign]
    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    sched.start()
    try:
        _wait(lambda: len(runs(factory)) == 2)
    finally:
        sched.shutdown()
    assert seen and set(seen) == {min(19, base + 7)}
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == base
