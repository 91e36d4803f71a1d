"""Parameter versions: every learned θ is appended, never overwritten."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from sqlalchemy import func, insert, select
from sqlalchemy.orm import Session

from controller.model.params import COST_NAMES, STATE_NAMES, ParamBounds
from service.core.errors import FieldError, InvalidError
from service.db.models import Building, ParamVersion
from service.db.session import now_ts
from service.repo._sql import id_in, id_slices


def check_theta_state(
    theta_state: Mapping[str, float], *, bounds: ParamBounds | None = None, prefix: str = ""
) -> list[FieldError]:
    """Field errors of a θ_state mapping: missing names, non-finite or out-of-bounds values."""
    ranges = (bounds or ParamBounds()).ranges
    errors: list[FieldError] = []
    for name in STATE_NAMES:
        where = f"{prefix}{name}"
        if name not in theta_state:
            errors.append(FieldError(where, "required"))
            continue
        value = float(theta_state[name])
        low, high = ranges[name]
        if not math.isfinite(value):
            errors.append(FieldError(where, "must be finite"))
        elif not low <= value <= high:
            errors.append(FieldError(where, f"must lie in [{low:g}, {high:g}]"))
    return errors


def check_param_version(
    theta_state: Mapping[str, float],
    theta_cost: Mapping[str, float] | None,
    *,
    bounds: ParamBounds | None = None,
) -> None:
    """InvalidError unless θ_state is physically plausible (``bounds``, default
    :class:`ParamBounds`) and θ_cost, when given, finite and positive."""
    errors = check_theta_state(theta_state, bounds=bounds, prefix="theta_state.")
    if theta_cost is not None:
        for name in COST_NAMES:
            value = theta_cost.get(name)
            if value is None or not (math.isfinite(float(value)) and float(value) > 0):
                errors.append(FieldError(f"theta_cost.{name}", "must be finite and > 0"))
    if errors:
        raise InvalidError("implausible parameters", errors)


def version_row(
    *,
    building_id: str,
    version: int,
    theta_state: Mapping[str, float],
    theta_cost: Mapping[str, float] | None = None,
    losses: Mapping[str, Any] | None = None,
    identifiability: Mapping[str, Any] | None = None,
    reason: str,
    created_ts: int | None = None,
    learned_until_ts: int | None = None,
    calibration_state: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The column values of one version row as :func:`add_param_version` stores them
    (call :func:`check_param_version` first)."""
    return {
        "building_id": building_id,
        "version": int(version),
        "theta_state": {n: float(theta_state[n]) for n in STATE_NAMES}
        # A two-node model's mass capacitance (service.cycle.model_structure).
        | ({"C_m": float(theta_state["C_m"])} if "C_m" in theta_state else {}),
        "theta_cost": None if theta_cost is None else {n: float(theta_cost[n]) for n in COST_NAMES},
        "losses": dict(losses) if losses is not None else None,
        "identifiability": dict(identifiability) if identifiability is not None else None,
        "reason": reason,
        "created_ts": now_ts() if created_ts is None else created_ts,
        "learned_until_ts": learned_until_ts,
        "calibration_state": None if calibration_state is None else dict(calibration_state),
    }


def add_param_version(
    session: Session,
    *,
    building_id: str,
    theta_state: Mapping[str, float],
    theta_cost: Mapping[str, float] | None = None,
    losses: Mapping[str, Any] | None = None,
    identifiability: Mapping[str, Any] | None = None,
    reason: str,
    created_ts: int | None = None,
    bounds: ParamBounds | None = None,
) -> ParamVersion:
    """Append the next version (1, 2, …) of a building's parameters.

    θ_state must be physically plausible (``bounds``, default :class:`ParamBounds`) and
    θ_cost positive: InvalidError otherwise, and nothing is stored.
    """
    check_param_version(theta_state, theta_cost, bounds=bounds)
    latest = latest_version_numbers(session, building_ids=[building_id])[building_id]
    values = version_row(
        building_id=building_id, version=latest + 1, theta_state=theta_state,
        theta_cost=theta_cost, losses=losses, identifiability=identifiability, reason=reason,
        created_ts=created_ts,
    )  # fmt: skip
    values.pop("learned_until_ts")
    values.pop("calibration_state")
    row = ParamVersion(**values)
    session.add(row)
    session.flush()
    return row


def add_param_versions(session: Session, *, rows: Sequence[Mapping[str, Any]]) -> None:
    """Insert version rows (:func:`version_row`, already checked) in one executemany.

    The (building, version) unique constraint makes a concurrent writer of the same
    version number fail the transaction rather than duplicate it."""
    if rows:
        session.execute(insert(ParamVersion), [dict(r) for r in rows])


def latest_param_version(session: Session, *, building_id: str) -> ParamVersion | None:
    """The newest version of a building's parameters, None before the first."""
    stmt = (
        select(ParamVersion)
        .where(ParamVersion.building_id == building_id)
        .order_by(ParamVersion.version.desc())
        .limit(1)
    )
    return session.scalar(stmt)


def list_param_versions(
    session: Session, *, building_id: str, before_version: int | None = None, limit: int = 50
) -> list[ParamVersion]:
    """Versions newest first, those below ``before_version`` when given (keyset paging)."""
    stmt = select(ParamVersion).where(ParamVersion.building_id == building_id)
    if before_version is not None:
        stmt = stmt.where(ParamVersion.version < before_version)
    return list(session.scalars(stmt.order_by(ParamVersion.version.desc()).limit(limit)))


def count_param_versions(session: Session) -> dict[str, int]:
    """Number of parameter versions per building id."""
    stmt = select(ParamVersion.building_id, func.count()).group_by(ParamVersion.building_id)
    return {b: int(n) for b, n in session.execute(stmt)}


def newest_version_numbers(session: Session) -> dict[str, int]:
    """The highest version number of every building that has a version: one index lookup
    per building (a correlated subquery on the (building, version) key), so the cost does
    not grow with the number of versions stored."""
    newest = (
        select(func.max(ParamVersion.version))
        .where(ParamVersion.building_id == Building.id)
        .scalar_subquery()
    )
    return {b: int(v) for b, v in session.execute(select(Building.id, newest)) if v is not None}


def usable_versions(
    session: Session, *, building_ids: Sequence[str], hour_ts: int
) -> dict[str, ParamVersion]:
    """Per building, the newest version learned from data before ``hour_ts`` (operator
    versions, ``learned_until_ts`` None, first in line only when nothing was learned):
    ``ROW_NUMBER()`` over each building's versions in that order, one statement. A
    building without such a version is absent."""
    learned = func.coalesce(ParamVersion.learned_until_ts, -1)
    rank = (
        func.row_number()
        .over(
            partition_by=ParamVersion.building_id,
            order_by=(learned.desc(), ParamVersion.version.desc()),
        )
        .label("rank")
    )
    out: dict[str, ParamVersion] = {}
    for part in id_slices(list(dict.fromkeys(building_ids))):
        ranked = (
            select(ParamVersion.id, rank)
            .where(
                id_in(session, ParamVersion.building_id, part),
                ParamVersion.learned_until_ts.is_(None) | (ParamVersion.learned_until_ts < hour_ts),
            )
            .subquery()
        )
        stmt = (
            select(ParamVersion)
            .join(ranked, ParamVersion.id == ranked.c.id)
            .where(ranked.c.rank == 1)
        )
        for row in session.scalars(stmt):
            out[row.building_id] = row
    return out


def buildings_with_reason(
    session: Session, *, building_ids: Sequence[str], reason: str
) -> set[str]:
    """The buildings of ``building_ids`` with at least one version of this ``reason``."""
    out: set[str] = set()
    for part in id_slices(list(dict.fromkeys(building_ids))):
        stmt = (
            select(ParamVersion.building_id)
            .where(id_in(session, ParamVersion.building_id, part), ParamVersion.reason == reason)
            .distinct()
        )
        out.update(session.scalars(stmt))
    return out


def latest_version_numbers(session: Session, *, building_ids: Sequence[str]) -> dict[str, int]:
    """The highest version number of each building (0 before the first), one statement."""
    out = dict.fromkeys(building_ids, 0)
    for part in id_slices(list(out)):
        stmt = (
            select(ParamVersion.building_id, func.max(ParamVersion.version))
            .where(id_in(session, ParamVersion.building_id, part))
            .group_by(ParamVersion.building_id)
        )
        for b, v in session.execute(stmt):
            out[b] = int(v or 0)
    return out
