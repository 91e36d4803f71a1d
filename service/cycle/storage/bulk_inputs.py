"""Bulk reads of the fleet cycle: stale hours of many buildings, and their inputs.

A chunk of buildings is read in one read transaction with a fixed number of statements,
whatever the chunk's size: :func:`~service.cycle.storage.inputs.load_inputs_many` reads each
table once for the chunk (the single-building :func:`~service.cycle.storage.inputs.load_inputs`
is that function for a batch of one, so both read the same things), and the resample
step finds the chunk's out-of-date hourly rows with two per-building counts
(:func:`~service.cycle.storage.late_samples.stale_candidates`).

Isolation: a building whose inputs cannot be assembled is reported alone. Should a bulk
statement itself fail, the chunk is read again building by building, so one building's
bad row never costs the others their inputs.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from sqlalchemy.orm import Session

from service.core.settings import Settings
from service.cycle.hour_inputs import INITIAL_FIT, CycleInputs
from service.cycle.storage.inputs import load_inputs_many
from service.cycle.storage.late_samples import refresh_stale_many, stale_candidates
from service.cycle.storage.window import history_starts
from service.cycle.timing import PhaseTimer
from service.db.models import Building
from service.repo.buildings import get_buildings
from service.repo.params import buildings_with_reason
from service.repo.telemetry import lock_buildings

log = logging.getLogger("bldgctl.cycle")


def prefetch_buildings(session: Session, ids: Sequence[str]) -> dict[str, Building]:
    """Load the buildings ``ids`` into the session in bulk; the ones that exist, by id."""
    return get_buildings(session, building_ids=ids)


def stale_buildings(
    session: Session, ids: Sequence[str], *, start_ts: int, end_ts: int
) -> set[str]:
    """The buildings of ``ids`` whose hourly rows in [start, end) may be out of date
    (:func:`~service.cycle.storage.late_samples.stale_candidates`; the refresh tests them
    exactly)."""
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

    The look-back is the history the hour will read
    (:func:`~service.cycle.storage.window.history_starts`: the full ``cycle_history_days`` for a
    building that may need it, the recent hours for a steady-state one), one scan per distinct
    start. Only the buildings the bulk scan finds are locked and refreshed, together
    (:func:`~service.cycle.storage.late_samples.refresh_stale_many`). Returns the refreshed hours by
    building. The caller commits.
    """
    buildings = get_buildings(session, building_ids=ids)
    known = [b for b in dict.fromkeys(ids) if b in buildings]
    fitted = buildings_with_reason(session, building_ids=known, reason=INITIAL_FIT)
    starts = history_starts(buildings, known, fitted=fitted, hour_ts=hour_ts, settings=settings)
    groups: dict[int, list[str]] = {}
    for b in known:
        groups.setdefault(starts[b], []).append(b)
    found = {
        start: stale_buildings(session, group, start_ts=start, end_ts=hour_ts)
        for start, group in sorted(groups.items())
    }
    found = {start: c for start, c in found.items() if c}
    if len(found) > 1:
        # All candidates locked at once, in id order, as refresh_stale_many locks them
        # (two lockers taking the same rows in one order never deadlock).
        lock_buildings(session, building_ids=sorted(set().union(*found.values())))
    out: dict[str, list[int]] = {}
    for start, candidates in found.items():
        out.update(
            refresh_stale_many(
                session,
                building_ids=sorted(candidates),
                start_ts=start,
                end_ts=hour_ts,
                min_coverage=settings.min_hourly_coverage,
                now_ts=now_ts,
            )
        )
    return out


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
