"""The hourly cycle of one building (:func:`run_cycle`) and of all (:func:`run_due_cycles`).

For building b and the hour starting at ``at``: resample late samples, load the inputs
(telemetry before ``at`` only), learn and plan (:mod:`service.cycle.planning.compute`, the agent),
then write everything in one short transaction. A building's bad data never raises: the
hour gets the comfort-schedule fallback with the reason. Re-running an hour is safe: the
learning watermark keeps learning from repeating, and the plan is replaced.

Both run through the fleet's batched path (:func:`service.cycle.scheduling.fleet_hour.run_batch`);
one building is a batch of one.
"""

from __future__ import annotations

import logging

import torch
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.core.clock import Clock, hour_floor
from service.core.settings import Settings
from service.cycle.outcome import CycleOutcome
from service.cycle.scheduling.fleet_hour import BatchReport, run_batch
from service.db.models import Building

log = logging.getLogger("bldgctl.cycle")


def _torch_threads(threads: int) -> None:
    # Process-wide; more threads than idle cores slow a first fit down (docs/scaling.md).
    if threads > 0 and torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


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
    _torch_threads(settings.cycle.torch_threads)
    report = run_batch(
        factory, building_ids=[building_id], at_ts=at_ts, settings=settings, clock=clock
    )
    if building_id in report.skipped:
        raise report.skipped[building_id]
    (outcome,) = report.outcomes
    return outcome


def building_ids(factory: sessionmaker[Session]) -> list[str]:
    """Every building id, in order."""
    with factory() as session:
        return list(session.scalars(select(Building.id).order_by(Building.id)))


def run_due_report(
    factory: sessionmaker[Session],
    *,
    at_ts: int,
    settings: Settings,
    clock: Clock | None = None,
    only: list[str] | None = None,
) -> BatchReport:
    """:func:`run_due_cycles` with the batch's phase totals and skipped buildings."""
    _torch_threads(settings.cycle.torch_threads)
    ids = only if only is not None else building_ids(factory)
    report = run_batch(factory, building_ids=ids, at_ts=at_ts, settings=settings, clock=clock)
    for building_id, exc in report.skipped.items():
        log.error("cycle of %s for the hour at %d failed: %r", building_id, hour_floor(at_ts), exc)
    return report


def run_due_cycles(
    factory: sessionmaker[Session],
    *,
    at_ts: int,
    settings: Settings,
    clock: Clock | None = None,
    only: list[str] | None = None,
) -> list[CycleOutcome]:
    """Run the cycle of the hour holding ``at_ts`` for every building (or those in
    ``only``), batched in chunks of ``settings.cycle.batch_size``; a building that fails
    is logged and skips only itself."""
    report = run_due_report(factory, at_ts=at_ts, settings=settings, clock=clock, only=only)
    return report.outcomes


__all__ = ["CycleOutcome", "building_ids", "run_cycle", "run_due_cycles", "run_due_report"]
