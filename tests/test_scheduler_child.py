"""``cycle_in_child_process``: the scheduler's cycles run in a child process, write to the
same database, and this process announces the plans (its /action cache hears them)."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from pydantic import ValidationError
from sqlalchemy.orm import Session, sessionmaker

from controller.units import HOUR_S
from service import plan_events
from service.core.clock import ManualClock
from service.core.settings import CycleSettings, Settings
from service.cycle.scheduling.scheduler import ChildProcessCycles, HourlyScheduler
from service.db.engine import make_engine
from service.db.session import make_sessionmaker
from service.repo.plans import get_plan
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


def test_child_process_runs_the_hours_and_this_process_announces_them(
    factory: sessionmaker[Session], db_url: str
) -> None:
    heard: list[frozenset[str]] = []
    plan_events.add_listener(heard.append)
    settings = Settings(database_url=db_url, cycle=CycleSettings(in_child_process=True, nice=5))
    sched = HourlyScheduler(factory, settings, ManualClock(T + 2 * HOUR_S + 180), catch_up_hours=2)
    try:
        assert sched.child is not None
        done = sched.run_pending()
        assert [(o.hour_ts, o.building_id) for o in done] == [
            (T + k * HOUR_S, b) for k in (1, 2) for b in ("a", "b")
        ]
        assert sched.run_pending() == []  # recorded by the child: never twice
    finally:
        sched.shutdown()
        plan_events.remove_listener(heard.append)
    assert runs(factory) == [(b, T + k * HOUR_S) for k in (1, 2) for b in ("a", "b")]
    with factory() as s:
        plan = get_plan(s, building_id="a", hour_ts=T + 2 * HOUR_S)
        assert plan is not None and plan.source == "fallback"
        assert plan.generated_ts == T + 2 * HOUR_S + 180  # the scheduler's clock, in the child
    assert heard == [frozenset({"a", "b"})] * 2


def test_auto_keeps_small_hours_in_the_thread_and_sends_fleet_hours_to_the_child(
    factory: sessionmaker[Session], db_url: str
) -> None:
    settings = Settings(database_url=db_url, cycle=CycleSettings(child_min_buildings=2))
    assert settings.cycle.in_child_process == "auto"
    sched = HourlyScheduler(factory, settings, ManualClock(T + 2 * HOUR_S + 180), catch_up_hours=2)
    try:
        assert (sched.in_child(1), sched.in_child(2)) == (False, True)
        sched.run_hour(T + HOUR_S, ["a"])
        assert sched.child is None  # one building: no second process was started
        done = sched.run_pending()  # hour 1: b alone (thread); hour 2: a and b (child)
        assert [(o.hour_ts, o.building_id) for o in done] == [
            (T + HOUR_S, "b"), (T + 2 * HOUR_S, "a"), (T + 2 * HOUR_S, "b")
        ]  # fmt: skip
        assert sched.child is not None
    finally:
        sched.shutdown()
    assert runs(factory) == [(b, T + k * HOUR_S) for k in (1, 2) for b in ("a", "b")]


@pytest.mark.parametrize(
    ("placement", "serves_api", "fleet_hour_in_child"),
    [("auto", True, True), ("auto", False, False), (True, False, True), (False, True, False)],
)
def test_placement_follows_the_setting_and_whether_an_api_shares_the_process(
    db_url: str, placement: bool | str, serves_api: bool, fleet_hour_in_child: bool
) -> None:
    settings = Settings(database_url=db_url, cycle=CycleSettings(in_child_process=placement))
    engine = make_engine(db_url)
    sched = HourlyScheduler(
        make_sessionmaker(engine), settings, ManualClock(T), serves_api=serves_api
    )
    try:
        assert sched.in_child(1) is (placement is True)
        assert sched.in_child(settings.cycle.child_min_buildings) is fleet_hour_in_child
    finally:
        sched.shutdown()
        engine.dispose()


@pytest.mark.parametrize(("raw", "value"), [("true", True), ("false", False), ("auto", "auto")])
def test_the_placement_reads_from_the_environment(
    monkeypatch: pytest.MonkeyPatch, raw: str, value: bool | str
) -> None:
    monkeypatch.setenv("BLDGCTL_CYCLE_IN_CHILD_PROCESS", raw)
    assert Settings().cycle.in_child_process == value


def test_an_unknown_placement_is_refused_with_the_field_named(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setenv("BLDGCTL_CYCLE_IN_CHILD_PROCESS", "sometimes")
    with pytest.raises(ValidationError, match=r"CycleSettings\s+in_child_process"):
        Settings()


def _gone(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return True
    return "\nState:\tZ" in status  # exited; whoever adopted it has not reaped it yet


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads /proc (Linux)")
def test_the_child_outlives_stop_signals_but_not_its_parent(tmp_path: Path) -> None:
    # The parent holds the hour's lock: an orphan would compute an hour another replica
    # now leads.
    script = (
        "import sys\n"
        "from service.cycle.scheduling.scheduler import ChildProcessCycles\n"
        "from service.core.settings import Settings\n"
        f"c = ChildProcessCycles(Settings(database_url='sqlite:///{tmp_path / 'x.db'}'))\n"
        "print(c.pid(), flush=True)\n"
        "sys.stdin.read()\n"
    )
    with subprocess.Popen(
        [sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL, text=True, cwd=Path(__file__).resolve().parents[1],
    ) as parent:  # fmt: skip
        try:
            assert parent.stdout is not None
            child = int(parent.stdout.readline())
            # Ctrl-C and systemd signal the whole group: the child leaves its end to the
            # parent, which lets a running cycle finish first.
            os.kill(child, signal.SIGINT)
            os.kill(child, signal.SIGTERM)
            time.sleep(0.3)
            assert not _gone(child)
            parent.send_signal(signal.SIGKILL)
            parent.wait(10)
            deadline = time.monotonic() + 10
            while not _gone(child):
                assert time.monotonic() < deadline, "the child outlived its parent by 10 s"
                time.sleep(0.05)
        finally:
            if parent.poll() is None:
                parent.kill()


def test_a_dead_child_is_replaced_and_the_hour_runs_in_the_new_one(
    factory: sessionmaker[Session], db_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    child = ChildProcessCycles(Settings(database_url=db_url))
    try:
        first = child.pid()
        os.kill(first, signal.SIGKILL)  # as the out-of-memory killer would
        deadline = time.monotonic() + 10
        while not _gone(first):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        with caplog.at_level(logging.ERROR, logger="bldgctl.scheduler"):
            done = child.run_due_cycles(T + HOUR_S, ["a"], ManualClock(T + HOUR_S + 180))
        assert [(o.hour_ts, o.building_id) for o in done] == [(T + HOUR_S, "a")]
        assert "child process died" in caplog.text
        assert child.pid() != first
    finally:
        child.shutdown()
    assert runs(factory) == [("a", T + HOUR_S)]
