"""The hourly cycle of a fleet: every building due in an hour, in chunks, batched.

Per chunk of ``settings.cycle.batch_size`` buildings:

1. ``resample``: a few grouped statements find the buildings that may have stale hourly
   rows; only those are locked and resampled together
   (:func:`service.cycle.storage.bulk_inputs.refresh_chunk`), in one write transaction;
2. ``load`` (and ``forecast``): every building's inputs, one statement per table for the
   chunk, in one read transaction (:func:`service.cycle.storage.bulk_inputs.load_chunk`);
3. ``learn``, ``calibrate``, ``solve`` (and ``fit`` for first fits): batched over the chunk
   (:func:`service.cycle.planning.batch.compute_many`);
4. ``write``: every building's outcome in one write transaction, with bulk statements
   (:func:`service.cycle.storage.writes.write_cycles`). Should that transaction fail, the chunk's
   buildings are written one transaction each, so one building's failure loses only its
   own hour. After each commit, :func:`service.plan_events.notify_plans_changed` tells
   this process's listeners (the API's action cache) which buildings' plans changed.

Writes are keyed by (building, hour): a repeated run of an hour replaces the plan and
the run record, and learning never repeats (the watermark). Each outcome's ``phases_s``
is its chunk's phase times divided by the buildings written (exact for a batch of one);
:class:`BatchReport` holds the totals.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator, Sequence
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field, replace

from sqlalchemy.orm import Session, sessionmaker

from service.actions import Action, served
from service.core.clock import Clock, SystemClock, hour_floor
from service.core.errors import NotFoundError
from service.core.settings import Settings
from service.core.timeutil import iso
from service.cycle.hour_inputs import CycleInputs
from service.cycle.outcome import CycleOutcome
from service.cycle.planning.batch import compute_many
from service.cycle.planning.config import agent_config
from service.cycle.planning.decision import Decision
from service.cycle.storage.bulk_inputs import load_chunk, refresh_chunk
from service.cycle.storage.writes import write_cycles
from service.cycle.timing import PHASES, PhaseTimer
from service.db.session import session_scope
from service.plan_events import notify_plans_changed

log = logging.getLogger("bldgctl.cycle")
_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()


@contextmanager
def building_locks(ids: Sequence[str]) -> Iterator[None]:
    """Hold this process's lock of every building in ``ids`` (the API's POST /cycle and the
    scheduler may race); taken in sorted order, so two batches never deadlock."""
    with _LOCKS_GUARD:
        locks = [_LOCKS.setdefault(b, threading.Lock()) for b in sorted(set(ids))]
    with ExitStack() as stack:
        for lock in locks:
            stack.enter_context(lock)
        yield


@dataclass
class BatchReport:
    """What one hour's fleet cycle did: outcomes, skipped buildings, summed phase times."""

    hour_ts: int
    outcomes: list[CycleOutcome] = field(default_factory=list)
    skipped: dict[str, Exception] = field(default_factory=dict)  # building → why no run
    phases_s: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PHASES, 0.0))
    chunks: int = 0

    @property
    def total_s(self) -> float:
        return sum(self.phases_s.values())


def run_batch(
    factory: sessionmaker[Session],
    *,
    building_ids: Sequence[str],
    at_ts: int,
    settings: Settings,
    clock: Clock | None = None,
    batch_size: int | None = None,
) -> BatchReport:
    """Run the hour holding ``at_ts`` for ``building_ids``, ``batch_size`` at a time
    (default ``settings.cycle.batch_size``). Never raises for a building's data or its
    solve; a building whose inputs cannot be read is logged and listed in ``skipped``."""
    hour = hour_floor(at_ts)
    size = max(1, batch_size or settings.cycle.batch_size)
    report = BatchReport(hour_ts=hour)
    ids = list(dict.fromkeys(building_ids))
    for k in range(0, len(ids), size):
        chunk = ids[k : k + size]
        timer = _run_chunk(factory, chunk, hour, settings, clock or SystemClock(), report)
        for name, seconds in timer.seconds.items():
            report.phases_s[name] = report.phases_s.get(name, 0.0) + seconds
        report.chunks += 1
    return report


def _run_chunk(
    factory: sessionmaker[Session],
    chunk: list[str],
    hour: int,
    settings: Settings,
    clock: Clock,
    report: BatchReport,
) -> PhaseTimer:
    cfg = agent_config(settings)
    timer = PhaseTimer()
    with building_locks(chunk):
        started = clock.now_ts()
        with timer.phase("resample"), session_scope(factory) as session:
            refresh_chunk(session, chunk, hour_ts=hour, settings=settings, now_ts=clock.now_ts())
        with timer.phase("load"), factory() as session:
            inputs, errors = load_chunk(
                session, chunk, hour_ts=hour, settings=settings, timer=timer
            )
        for building_id, exc in errors.items():
            if not isinstance(exc, NotFoundError):
                log.error("cycle of %s for %s: inputs unreadable: %r", building_id, iso(hour), exc)
            report.skipped[building_id] = exc
        todo = [inputs[b] for b in chunk if b in inputs]
        decisions = compute_many(
            todo, cfg, timer, min_history_h=settings.cycle.min_history_h,
            online_window_h=settings.cycle.online_window_h,
        )  # fmt: skip
        share = {k: v / max(1, len(todo)) for k, v in timer.seconds.items()}
        with timer.phase("write"):
            written = _write(
                factory, todo, decisions, started, clock, share, report, settings.setpoint_step_c
            )
    share = {k: v / max(1, len(written)) for k, v in timer.seconds.items()}
    report.outcomes.extend(replace(o, phases_s=dict(share)) for o in written)
    return timer


def _write(
    factory: sessionmaker[Session],
    todo: list[CycleInputs],
    decisions: list[Decision],
    started: int,
    clock: Clock,
    phases: dict[str, float],
    report: BatchReport,
    setpoint_step_c: float,
) -> list[CycleOutcome]:
    pairs = list(zip(todo, decisions, strict=True))
    if not pairs:
        return []
    try:
        with session_scope(factory) as session:
            stored = write_cycles(
                session, items=pairs, started_ts=started, now_ts=clock.now_ts(), phases=phases
            )
    except Exception:
        log.exception("writing %d cycle outcomes in one transaction failed: one by one", len(pairs))
    else:
        notify_plans_changed(i.building_id for i in todo)  # after the commit
        return [
            _outcome(i, d, *s, phases, setpoint_step_c)
            for (i, d), s in zip(pairs, stored, strict=True)
        ]
    outcomes = []
    for inputs, d in pairs:
        try:
            with session_scope(factory) as session:
                (one,) = write_cycles(
                    session, items=[(inputs, d)], started_ts=started, now_ts=clock.now_ts(),
                    phases=phases,
                )  # fmt: skip
        except Exception as exc:
            log.exception("writing the cycle of %s failed", inputs.building_id)
            report.skipped[inputs.building_id] = exc
            continue
        notify_plans_changed([inputs.building_id])
        outcomes.append(_outcome(inputs, d, *one, phases, setpoint_step_c))
    return outcomes


def _outcome(
    inputs: CycleInputs,
    d: Decision,
    action: Action,
    version: int | None,
    phases: dict[str, float],
    setpoint_step_c: float,
) -> CycleOutcome:
    """What the cycle did; its action as ``/action`` serves it (setpoints rounded)."""
    return CycleOutcome(
        building_id=inputs.building_id,
        hour_ts=inputs.hour_ts,
        source="mpc" if action.source == "mpc" else "fallback",
        reason=action.reason,
        phases_s=dict(phases),
        param_version=version,
        learning=d.learning,
        action=served(action, setpoint_step_c).as_json(),
    )


__all__ = ["BatchReport", "building_locks", "run_batch"]
