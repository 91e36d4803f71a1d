"""The hourly cycle of one building (:func:`run_cycle`) and of all (:func:`run_due_cycles`).

For building b and the hour starting at ``at``: resample late samples, load the inputs
(telemetry before ``at`` only), learn and plan (:mod:`service.cycle.compute`, the agent),
then write everything in one short transaction. A building's bad data never raises: the
hour gets the comfort-schedule fallback with the reason. Re-running an hour is safe: the
learning watermark keeps learning from repeating, and the plan is replaced.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from controller.resample import HOUR_S
from service.clock import Clock, SystemClock, hour_floor
from service.cycle.compute import compute
from service.cycle.config import agent_config
from service.cycle.inputs import load_inputs
from service.cycle.resample import refresh_stale_hours
from service.cycle.store import write_cycle
from service.cycle.timing import PhaseTimer
from service.db.models import Building
from service.db.session import session_scope
from service.settings import Settings

log = logging.getLogger("bldgctl.cycle")
_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_GUARD = threading.Lock()


def _building_lock(building_id: str) -> threading.Lock:
    # One cycle per building at a time in this process (API and scheduler may race).
    with _LOCKS_GUARD:
        return _LOCKS.setdefault(building_id, threading.Lock())


def _torch_threads(threads: int) -> None:
    # Process-wide: measured on 2 busy cores, 2 threads made a first fit ~8× slower than 1.
    if threads > 0 and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


@dataclass(frozen=True)
class CycleOutcome:
    """What one cycle did for one building and hour (see docs of the interface)."""

    building_id: str
    hour_ts: int
    source: Literal["mpc", "fallback"]
    reason: str
    phases_s: dict[str, float]
    param_version: int | None
    learning: dict[str, Any]
    action: dict[str, Any] = field(repr=False)

    def action_json(self) -> dict[str, Any]:
        """The body GET /v1/buildings/{id}/action?at=hour_ts returns for this hour."""
        return dict(self.action)

    @property
    def total_s(self) -> float:
        return sum(self.phases_s.values())


def run_cycle(
    factory: sessionmaker[Session],
    *,
    building_id: str,
    at_ts: int,
    settings: Settings,
    clock: Clock | None = None,
) -> CycleOutcome:
    """Run the cycle for the hour starting at ``hour_floor(at_ts)``.

    Uses only telemetry with ``ts`` before that hour. ``clock`` stamps the run and the
    plan (default: the wall clock). Raises NotFoundError for an unknown building and
    database errors; never for the building's data.
    """
    hour = hour_floor(at_ts)
    clock = clock or SystemClock()
    cfg = agent_config(settings)
    _torch_threads(settings.cycle_torch_threads)
    with _building_lock(building_id):
        timer = PhaseTimer()
        started = clock.now_ts()
        lookback_s = settings.cycle_history_days * 24 * HOUR_S
        with timer.phase("resample"), session_scope(factory) as session:
            refresh_stale_hours(
                session, building_id=building_id, start_ts=hour - lookback_s, end_ts=hour,
                min_coverage=settings.min_hourly_coverage, now_ts=clock.now_ts(),
            )  # fmt: skip
        with timer.phase("load"), factory() as session:
            inputs = load_inputs(
                session, building_id=building_id, hour_ts=hour, settings=settings, timer=timer
            )
        decision = compute(
            inputs, cfg, timer, min_history_h=settings.cycle_min_history_h,
            online_window_h=settings.cycle_online_window_h,
        )  # fmt: skip
        with timer.phase("write"), session_scope(factory) as session:
            action, version = write_cycle(
                session, inputs=inputs, decision=decision, started_ts=started,
                now_ts=clock.now_ts(), phases=timer.seconds,
            )  # fmt: skip
    body = action.as_json()
    return CycleOutcome(
        building_id=building_id,
        hour_ts=hour,
        source="mpc" if action.source == "mpc" else "fallback",
        reason=action.reason,
        phases_s=dict(timer.seconds),
        param_version=version,
        learning=decision.learning,
        action=body,
    )


def building_ids(factory: sessionmaker[Session]) -> list[str]:
    """Every building id, in order."""
    with factory() as session:
        return list(session.scalars(select(Building.id).order_by(Building.id)))


def run_due_cycles(
    factory: sessionmaker[Session],
    *,
    at_ts: int,
    settings: Settings,
    clock: Clock | None = None,
    only: list[str] | None = None,
) -> list[CycleOutcome]:
    """Run the cycle of the hour holding ``at_ts`` for every building (or those in
    ``only``), each on its own; one building's failure is logged and skips only it."""
    outcomes = []
    for building_id in only if only is not None else building_ids(factory):
        try:
            outcomes.append(
                run_cycle(factory, building_id=building_id, at_ts=at_ts, settings=settings,
                          clock=clock)
            )  # fmt: skip
        except Exception:
            log.exception("cycle of %s for the hour at %d failed", building_id, hour_floor(at_ts))
    return outcomes


__all__ = ["CycleOutcome", "building_ids", "run_cycle", "run_due_cycles"]
