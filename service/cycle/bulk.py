"""Bulk reads of the fleet cycle: stale hours of many buildings, and their inputs.

A chunk of buildings is read in one read transaction. The buildings' rows come in one
query (then every per-building look-up of a building hits the session's identity map),
the stale-hour scan of the resample step is one grouped query for the whole chunk, and
each building's :class:`~service.cycle.inputs.CycleInputs` is built by the very
:func:`~service.cycle.inputs.load_inputs` the single-building cycle uses, so whatever
that function reads (holds, prices, …) the fleet cycle reads too.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import cast

from sqlalchemy import Table, func, select
from sqlalchemy.orm import Session

from controller.resample import HOUR_S
from service.cycle.inputs import CycleInputs, load_inputs
from service.cycle.resample import refresh_stale_hours
from service.cycle.timing import PhaseTimer
from service.db.models import Building, Telemetry, TelemetryHourly
from service.settings import Settings

log = logging.getLogger("bldgctl.cycle")
_T = cast(Table, Telemetry.__table__)
_H = cast(Table, TelemetryHourly.__table__)
# Keeps IN (...) lists well below SQLite's and psycopg's parameter limits.
_IN_MAX = 900


def _slices(ids: Sequence[str]) -> list[Sequence[str]]:
    return [ids[i : i + _IN_MAX] for i in range(0, len(ids), _IN_MAX)]


def prefetch_buildings(session: Session, ids: Sequence[str]) -> dict[str, Building]:
    """Load the buildings ``ids`` into the session in bulk; the ones that exist, by id."""
    out: dict[str, Building] = {}
    for part in _slices(ids):
        for b in session.scalars(select(Building).where(Building.id.in_(part))):
            out[b.id] = b
    return out


def stale_buildings(
    session: Session, ids: Sequence[str], *, start_ts: int, end_ts: int
) -> set[str]:
    """The buildings of ``ids`` with an hour in [start, end) whose raw samples are newer than
    its hourly row, or that has samples and no row (the test of
    :func:`service.cycle.resample.stale_hours`, for many buildings in one query each)."""
    hour = (_T.c.ts // HOUR_S) * HOUR_S
    stale: set[str] = set()
    for part in _slices(ids):
        raw = (
            select(
                _T.c.building_id.label("b"), hour.label("h"), func.max(_T.c.received_ts).label("r")
            )
            .where(_T.c.building_id.in_(part), _T.c.ts >= start_ts, _T.c.ts < end_ts)
            .group_by(_T.c.building_id, hour)
            .subquery()
        )
        stmt = (
            select(raw.c.b)
            .distinct()
            .select_from(
                raw.outerjoin(_H, (_H.c.building_id == raw.c.b) & (_H.c.hour_ts == raw.c.h))
            )
            .where(_H.c.computed_ts.is_(None) | (raw.c.r > _H.c.computed_ts))
        )
        stale.update(str(b) for b in session.scalars(stmt))
    return stale


def refresh_chunk(
    session: Session,
    ids: Sequence[str],
    *,
    hour_ts: int,
    settings: Settings,
    now_ts: int,
) -> dict[str, list[int]]:
    """Step 1 for a chunk: resample the stale hours of each building's look-back.

    Only the buildings the bulk scan finds stale are refreshed, each with
    :func:`~service.cycle.resample.refresh_stale_hours`. Returns the refreshed hours by
    building. The caller commits.
    """
    start = hour_ts - settings.cycle_history_days * 24 * HOUR_S
    out: dict[str, list[int]] = {}
    for building_id in sorted(stale_buildings(session, ids, start_ts=start, end_ts=hour_ts)):
        out[building_id] = refresh_stale_hours(
            session, building_id=building_id, start_ts=start, end_ts=hour_ts,
            min_coverage=settings.min_hourly_coverage, now_ts=now_ts,
        )  # fmt: skip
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
    prefetch_buildings(session, ids)
    inputs: dict[str, CycleInputs] = {}
    errors: dict[str, Exception] = {}
    for k, building_id in enumerate(ids):
        try:
            inputs[building_id] = load_inputs(
                session, building_id=building_id, hour_ts=hour_ts, settings=settings, timer=timer
            )
        except Exception as exc:  # isolated per building, reported by the caller
            errors[building_id] = exc
            # A failed statement aborts a PostgreSQL transaction: start a new one.
            session.rollback()
            prefetch_buildings(session, ids[k + 1 :])
    return inputs, errors


__all__ = ["load_chunk", "prefetch_buildings", "refresh_chunk", "stale_buildings"]
