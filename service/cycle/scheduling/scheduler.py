"""The hourly scheduler inside ``bldgctl serve``: APScheduler 3 in a background thread.

Every hour at ``minute`` past (default :02, so the hour's last samples have arrived) it
runs the cycle of the hour that just started for every building. At start it first
catches up, in order, on the last ``catch_up_hours`` hours that have no run recorded in
``cycle_runs``; the same table makes sure no hour runs twice, across restarts too.

It asks the injected :class:`~service.core.clock.Clock` what time it is. On the wall clock a
cron trigger fires the job; under any other clock (the demo's accelerated one, a manual
one in tests) an interval job polls the clock every ``poll_s`` seconds and runs each
newly due hour. Both call :meth:`HourlyScheduler.run_pending`.

With ``cycle_in_child_process`` the cycle's computation runs in one long-lived child
process (:class:`ChildProcessCycles`) instead of this thread. A thread of the API's
process shares its GIL, which has no priorities: niceness orders the CPU, not the lock.
With the cycle in the child, ``/action``'s tail latency under load stays far lower than
with it in this thread (bench/api_load.py; the figures are in docs/scaling.md).
``auto`` (the default) keeps an
hour of a few buildings in this thread, which spares a gateway box a second process
with torch, and sends a fleet's hour (``cycle_child_min_buildings`` or more) to the
child, started at the first such hour. A scheduler without an API in its process
(``bldgctl worker``) has nothing to protect: ``serves_api=False`` makes ``auto`` mean
this thread. Either way the cycle runs ``cycle_nice`` below the API's CPU priority (the
child process, or this thread alone on Linux), and this process announces the hour's
plans (:mod:`service.plan_events`) once they are committed.

After the first run of each UTC day the same job runs the daily purge
(:class:`service.retention.PurgeTask`: the retention settings; one replica at a time on
PostgreSQL).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from datetime import UTC, datetime
from typing import Any, TypeVar

from apscheduler.schedulers.background import BackgroundScheduler
from apscheduler.triggers.cron import CronTrigger
from apscheduler.triggers.interval import IntervalTrigger
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from controller.units import HOUR_S
from service.core.clock import Clock, ManualClock, SystemClock, hour_floor
from service.core.metrics import Metrics
from service.core.settings import Settings
from service.core.timeutil import iso
from service.cycle.scheduling.leader import lead, shard_of
from service.cycle.scheduling.metrics import observe
from service.cycle.scheduling.priority import lower_this_thread
from service.cycle.scheduling.runner import CycleOutcome, building_ids, run_due_cycles
from service.db.models import CycleRun
from service.plan_events import notify_plans_changed
from service.retention import PurgeTask

log = logging.getLogger("bldgctl.scheduler")
JOB_ID = "hourly-cycle"
RETRY_JOB_ID = "hourly-cycle-retry"
_T = TypeVar("_T")


class HourlyScheduler:
    """Runs the hourly cycle of every building on schedule (see the module docstring).

    ``minute`` and ``catch_up_hours`` default to the settings' (``BLDGCTL_CYCLE_MINUTE``,
    ``BLDGCTL_CYCLE_CATCH_UP_HOURS``). ``trigger`` replaces the default trigger (cron on
    the wall clock, polling otherwise).
    ``serves_api``: whether an API shares this process (``auto`` placement then sends
    fleet-sized hours to the child process).
    """

    def __init__(
        self,
        factory: sessionmaker[Session],
        settings: Settings,
        clock: Clock,
        *,
        minute: int | None = None,
        catch_up_hours: int | None = None,
        trigger: Any = None,
        metrics: Metrics | None = None,
        poll_s: float | None = None,
        serves_api: bool = True,
    ) -> None:
        minute = settings.cycle.minute if minute is None else minute
        catch_up_hours = settings.cycle.catch_up_hours if catch_up_hours is None else catch_up_hours
        if not 0 <= minute <= 59 or catch_up_hours < 0:
            raise ValueError(f"minute: need 0–59 and catch_up_hours ≥ 0, got {minute}")
        self.factory, self.settings, self.clock = factory, settings, clock
        self.minute, self.catch_up_hours, self.metrics = minute, catch_up_hours, metrics
        if trigger is None:
            if isinstance(clock, SystemClock):
                trigger = CronTrigger(minute=minute, timezone=UTC)
            else:
                trigger = IntervalTrigger(seconds=poll_s or settings.cycle.poll_s, timezone=UTC)
        self.trigger = trigger
        self._scheduler = BackgroundScheduler(timezone=UTC)
        self._lock = threading.Lock()
        self.serves_api = serves_api
        self.child: ChildProcessCycles | None = None
        if settings.cycle.in_child_process is True:
            self.child = ChildProcessCycles(settings, nice=settings.cycle.nice)
        # The daily purge (service.retention), after the first run of each UTC day.
        self.purge = PurgeTask(factory.kw["bind"], settings)

    @property
    def running(self) -> bool:
        return bool(self._scheduler.running)

    def due_hour(self) -> int:
        """Start of the newest hour whose run is due (``minute`` past it has passed)."""
        return hour_floor(self.clock.now_ts() - self.minute * 60)

    def pending(self) -> list[tuple[int, list[str]]]:
        """Due hours, oldest first, with the buildings that have no run for them yet."""
        due = self.due_hour()
        hours = [due - k * HOUR_S for k in reversed(range(max(self.catch_up_hours, 1)))]
        ids = building_ids(self.factory)
        with self.factory() as session:
            stmt = select(CycleRun.building_id, CycleRun.hour_ts).where(
                CycleRun.hour_ts >= hours[0], CycleRun.hour_ts <= due
            )
            done = {(str(b), int(h)) for b, h in session.execute(stmt)}
        out = []
        for hour in hours:
            todo = [b for b in ids if (b, hour) not in done]
            if todo:
                out.append((hour, todo))
        return out

    def run_pending(self) -> list[CycleOutcome]:
        """Run every due hour without a recorded run, oldest first; none twice.

        With several replicas on PostgreSQL each (hour, shard) runs in the replica that
        holds its advisory lock (:mod:`service.cycle.scheduling.leader`); the others skip it and
        look again at their next poll, so a leader that dies is replaced.
        """
        outcomes: list[CycleOutcome] = []
        with self._lock:  # the start-up catch-up and the trigger never overlap
            for hour, todo in self.pending():
                done, _ = self.run_hour(hour, todo)
                outcomes.extend(done)
        return outcomes

    def _scheduled_run(self) -> None:
        """The jobs' entry, in the scheduler's own thread: below the API's priority when
        it computes the cycles itself (:mod:`service.cycle.scheduling.priority`)."""
        if self.settings.cycle.in_child_process is not True:
            lower_this_thread(self.settings.cycle.nice)
        self.run_pending()
        self.purge.run_if_due(self.clock.now_ts())

    def run_hour(self, hour: int, todo: list[str]) -> tuple[list[CycleOutcome], int]:
        """Run the buildings of ``todo`` still without a run for ``hour``, shard by shard,
        in each shard this process leads. Returns (outcomes, shards led by another
        process, whose buildings are left to it)."""
        shards = self.settings.cycle.shards
        groups: dict[int, list[str]] = {}
        for b in todo:
            groups.setdefault(shard_of(b, shards), []).append(b)
        outcomes: list[CycleOutcome] = []
        elsewhere = 0
        engine = self.factory.kw["bind"]
        for shard in sorted(groups):
            with lead(engine, hour, shard, shards) as leading:
                if not leading:
                    log.debug("%s shard %d: led by another replica", iso(hour), shard)
                    elsewhere += 1
                    continue
                left = self._without_run(hour, groups[shard])  # others may have run some
                if not left:
                    continue
                log.info("cycle for %s (shard %d/%d): %d building(s)", iso(hour), shard,
                         shards, len(left))  # fmt: skip
                done = self._run(hour, left)
                for outcome in done:
                    observe(self.metrics, outcome, self.factory)
                    log.info("ran %s %s: %s", outcome.building_id, iso(hour), outcome.source)
                outcomes.extend(done)
        return outcomes, elsewhere

    def in_child(self, buildings: int) -> bool:
        """Whether an hour with this many buildings to run goes to the child process."""
        return runs_in_child(self.settings, buildings, serves_api=self.serves_api)

    def _run(self, hour: int, ids: list[str]) -> list[CycleOutcome]:
        if not self.in_child(len(ids)):
            return run_due_cycles(
                self.factory, at_ts=hour, settings=self.settings, clock=self.clock, only=ids
            )
        if self.child is None:  # auto: the first fleet-sized hour; kept warm from then on
            log.info("%d buildings to run: fleet-sized hours go to a child process from now "
                     "on (cycle_in_child_process=auto)", len(ids))  # fmt: skip
            self.child = ChildProcessCycles(self.settings, nice=self.settings.cycle.nice)
        try:
            return self.child.run_due_cycles(hour, ids, self.clock)
        finally:
            # The child's own notices reach only its process; the API's cache is here.
            notify_plans_changed(ids)

    def _without_run(self, hour: int, ids: list[str]) -> list[str]:
        with self.factory() as session:
            stmt = select(CycleRun.building_id).where(CycleRun.hour_ts == hour)
            done = {str(b) for b in session.scalars(stmt)}
        return [b for b in ids if b not in done]

    def start(self) -> None:
        """Start the background thread; the first run (the catch-up) starts at once."""
        if not isinstance(self.trigger, CronTrigger):
            # A poll every second would otherwise log two lines a second.
            logging.getLogger("apscheduler.executors.default").setLevel(logging.WARNING)
        self._scheduler.add_job(
            self._scheduled_run,
            self.trigger,
            id=JOB_ID,
            coalesce=True,
            max_instances=1,
            misfire_grace_time=self.settings.cycle.misfire_grace_s,
            next_run_time=datetime.now(UTC),
        )
        if isinstance(self.trigger, CronTrigger) and self._shared_database():
            # Replicas: a replica that did not lead an hour looks again soon, so that the
            # hour is finished even if its leader dies.
            self._scheduler.add_job(
                self._scheduled_run,
                IntervalTrigger(seconds=self.settings.cycle.leader_retry_s),
                id=RETRY_JOB_ID, coalesce=True, max_instances=1,
            )  # fmt: skip
        self._scheduler.start()

    def _shared_database(self) -> bool:
        return bool(self.factory.kw["bind"].dialect.name == "postgresql")

    def shutdown(self, wait: bool = True) -> None:
        """Stop scheduling; with ``wait``, let a running cycle finish first."""
        if self._scheduler.running:
            self._scheduler.shutdown(wait=wait)
        if self.child is not None:
            self.child.shutdown()


def runs_in_child(settings: Settings, buildings: int, *, serves_api: bool = True) -> bool:
    """Whether a scheduler sends an hour with ``buildings`` to run to its child process:
    ``cycle_in_child_process``, where ``auto`` means fleet-sized hours
    (``cycle_child_min_buildings``) in a process that also serves the API."""
    placement = settings.cycle.in_child_process
    if placement == "auto":
        return serves_api and buildings >= settings.cycle.child_min_buildings
    return placement


class ChildProcessCycles:
    """:func:`~service.cycle.scheduling.runner.run_due_cycles` in one long-lived child process.

    The child (``spawn``: no state inherited from the API's threads) opens its own
    engine on ``settings.database_url``, lowers its CPU priority by ``nice`` (default
    ``settings.cycle.nice``; the API
    answers first; an hour's cycle has the rest of the hour), and keeps torch and the
    solver warm between hours. It sees the wall clock when the caller's clock is the
    wall clock, else that clock's time when the run was asked for.

    A child that dies (the kernel's out-of-memory killer, a crash in native code) is
    replaced, and the hour asked for runs once more in the new one: re-running an hour is
    safe (writes keyed by building and hour, learning never repeats). A second death in
    a row raises :class:`~concurrent.futures.process.BrokenProcessPool`; the next call
    starts a fresh child again.
    """

    def __init__(self, settings: Settings, *, nice: int | None = None) -> None:
        self._settings = settings
        self._nice = settings.cycle.nice if nice is None else nice
        self._pool = self._start()

    def _start(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=1, mp_context=multiprocessing.get_context("spawn"),
            initializer=_child_start, initargs=(self._settings, self._nice, os.getpid()),
        )  # fmt: skip

    def pid(self) -> int:
        """The child's process id (starts the child if it is not running yet)."""
        return self._call(os.getpid)

    def run_due_cycles(self, at_ts: int, ids: list[str], clock: Clock) -> list[CycleOutcome]:
        """Run (and wait for) the cycles of ``ids`` for the hour of ``at_ts``."""
        now = None if isinstance(clock, SystemClock) else clock.now_ts()
        return self._call(_child_run, at_ts, ids, now)

    def _call(self, fn: Callable[..., _T], *args: Any) -> _T:
        try:
            return self._pool.submit(fn, *args).result()
        except BrokenProcessPool:
            log.error("the cycle's child process died; running this once more in a new one")
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = self._start()
        # A second death raises; the next call finds the pool broken and replaces it.
        return self._pool.submit(fn, *args).result()

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


_CHILD: tuple[sessionmaker[Session], Settings] | None = None


def _child_start(settings: Settings, nice: int, parent_pid: int) -> None:
    from service.db.engine import make_engine
    from service.db.session import make_sessionmaker

    global _CHILD
    if nice > 0 and hasattr(os, "nice"):
        os.nice(nice)
    # Ctrl-C and systemd's stop signal the whole process group; the parent then lets the
    # running cycle finish and ends this process itself (or, if it dies, the watch does).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    threading.Thread(
        target=_exit_with_parent, args=(parent_pid,), name="parent-watch", daemon=True
    ).start()
    engine = make_engine(
        settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms,
        synchronous=settings.sqlite_synchronous,
    )  # fmt: skip
    _CHILD = (make_sessionmaker(engine), settings)


def _exit_with_parent(parent_pid: int, period_s: float = 0.05) -> None:
    """End the child within ``period_s`` of its parent's death (a SIGKILL included).

    The parent holds the hour's advisory lock; once it is gone another replica leads the
    hour, and an orphan child would go on computing and writing the same buildings. The
    other replica looks again only after ``cycle_leader_retry_s`` (30 s by default), long
    after this; and the writes are keyed by (building, hour), so even a late write
    replaces a plan rather than adding one.
    """
    while os.getppid() == parent_pid:
        time.sleep(period_s)
    os._exit(1)


def _child_run(at_ts: int, ids: list[str], now_ts: int | None) -> list[CycleOutcome]:
    assert _CHILD is not None, "the child process was not initialised"
    factory, settings = _CHILD
    clock: Clock = SystemClock() if now_ts is None else ManualClock(now_ts)
    return run_due_cycles(factory, at_ts=at_ts, settings=settings, clock=clock, only=ids)
