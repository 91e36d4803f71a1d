"""Bulk reads of the fleet cycle: stale hours of many buildings, and their inputs.

A chunk of buildings is read in one read transaction with a fixed number of statements,
whatever the chunk's size: :func:`~service.cycle.inputs.load_inputs_many` reads each
table once for the chunk (the single-building :func:`~service.cycle.inputs.load_inputs`
is that function for a batch of one, so both read the same things), and the resample
step finds the chunk's out-of-date hourly rows with two per-building counts
(:func:`~service.cycle.resample.stale_candidates`).

Isolation: a building whose inputs cannot be assembled is reported alone. Should a bulk
statement itself fail, the chunk is read again building by building, so one building's
bad row never costs the others their inputs.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from sqlalchemy.orm import Session

from controller.resample import HOUR_S
from service.cycle.inputs import CycleInputs, load_inputs_many
from service.cycle.resample import refresh_stale_many, stale_candidates
from service.cycle.timing import PhaseTimer
from service.db.models import Building
from service.repo.buildings import get_buildings
from service.settings import Settings

log = logging.getLogger("bldgctl.cycle")


def prefetch_buildings(session: Session, ids: Sequence[str]) -> dict[str, Building]:
    """Load the buildings ``ids`` into the session in bulk; the ones that exist, by id."""
    return get_buildings(session, building_ids=ids)


def stale_buildings(
    session: Session, ids: Sequence[str], *, start_ts: int, end_ts: int
) -> set[str]:
    """The buildings of ``ids`` whose hourly rows in [start, end) may be out of date
    (:func:`~service.cycle.resample.stale_candidates`; the refresh tests them exactly)."""
    return stale_candidates(session, ids, start_ts=start_ts, end_ts=end_ts)


def refresh_chunk(
    session: Session,
    ids: Sequence[str],
    *,
    hour_ts: int,
    settings: Settings,
    now_ts: int,
) -> dict[str, list[int]]:
    """Step 1 for a chunk: resample the stale hours of each building's look-back.

    Only the buildings the bulk scan finds are locked and refreshed, together
    (:func:`~service.cycle.resample.refresh_stale_many`). Returns the refreshed hours by
    building. The caller commits.
    """
    start = hour_ts - settings.cycle_history_days * 24 * HOUR_S
    candidates = stale_buildings(session, ids, start_ts=start, end_ts=hour_ts)
    if not candidates:
        return {}
    return refresh_stale_many(
        session, building_ids=sorted(candidates), start_ts=start, end_ts=hour_ts,
        min_coverage=settings.min_hourly_coverage, now_ts=now_ts,
    )  # fmt: skip


def load_chunk(
    session: Session,
    ids: Sequence[str],
    *,
    hour_ts: int,
    settings: Settings,
    timer: PhaseTimer,
) -> tuple[dict[str, CycleInputs], dict[str, Exception]]:
    """Every building's inputs for the hour, read in the session's one transaction.

    Returns (inputs by id, the error by id of each building whose inputs could not be
    read: deleted since it was listed, or a bug). One building's failure leaves the
    others' inputs as they are.
    """
    try:
        return load_inputs_many(
            session, building_ids=ids, hour_ts=hour_ts, settings=settings, timer=timer
        )
    except Exception:
        log.exception("reading the inputs of %d buildings together failed: one by one", len(ids))
        # A failed statement aborts a PostgreSQL transaction: start a new one.
        session.rollback()
    inputs: dict[str, CycleInputs] = {}
    errors: dict[str, Exception] = {}
    for building_id in ids:
        try:
            got, failed = load_inputs_many(
                session, building_ids=[building_id], hour_ts=hour_ts, settings=settings,
                timer=timer,
            )  # fmt: skip
        except Exception as exc:  # isolated per building, reported by the caller
            session.rollback()
            errors[building_id] = exc
            continue
        inputs.update(got)
        errors.update(failed)
    return inputs, errors


__all__ = ["load_chunk", "prefetch_buildings", "refresh_chunk", "stale_buildings"]
