"""``cycle_in_child_process``: the scheduler's cycles run in a child process, write to the
same database, and this process announces the plans (its /action cache hears them)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from sqlalchemy.orm import Session, sessionmaker
from test_cycle import new_building
from test_scheduler import runs

from service import plan_events
from service.clock import ManualClock
from service.cycle.scheduler import HourlyScheduler
from service.db.engine import make_engine
from service.db.session import make_sessionmaker
from service.repo.plans import get_plan
from service.settings import Settings

H = 3600
T = 1_700_000_000 // H * H


@pytest.fixture
def factory(db_url: str) -> Iterator[sessionmaker[Session]]:
    engine = make_engine(db_url)
    f = make_sessionmaker(engine)
    new_building(f, "a")
    new_building(f, "b")
    yield f
    engine.dispose()


def test_child_process_runs_the_hours_and_this_process_announces_them(
    factory: sessionmaker[Session], db_url: str
) -> None:
    heard: list[frozenset[str]] = []
    plan_events.add_listener(heard.append)
    settings = Settings(database_url=db_url, cycle_in_child_process=True, cycle_nice=5)
    sched = HourlyScheduler(factory, settings, ManualClock(T + 2 * H + 180), catch_up_hours=2)
    try:
        assert sched.child is not None
        done = sched.run_pending()
        assert [(o.hour_ts, o.building_id) for o in done] == [
            (T + k * H, b) for k in (1, 2) for b in ("a", "b")
        ]
        assert sched.run_pending() == []  # recorded by the child: never twice
    finally:
        sched.shutdown()
        plan_events.remove_listener(heard.append)
    assert runs(factory) == [(b, T + k * H) for k in (1, 2) for b in ("a", "b")]
    with factory() as s:
        plan = get_plan(s, building_id="a", hour_ts=T + 2 * H)
        assert plan is not None and plan.source == "fallback"
        assert plan.generated_ts == T + 2 * H + 180  # the scheduler's clock, in the child
    assert heard == [frozenset({"a", "b"})] * 2
