"""Parameter versions: every learned θ is appended, never overwritten."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from controller.params import COST_NAMES, STATE_NAMES, ParamBounds
from service.db.models import ParamVersion
from service.db.session import now_ts
from service.errors import FieldError, InvalidError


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
    errors = check_theta_state(theta_state, bounds=bounds, prefix="theta_state.")
    if theta_cost is not None:
        for name in COST_NAMES:
            value = theta_cost.get(name)
            if value is None or not (math.isfinite(float(value)) and float(value) > 0):
                errors.append(FieldError(f"theta_cost.{name}", "must be finite and > 0"))
    if errors:
        raise InvalidError("implausible parameters", errors)
    latest = session.scalar(
        select(func.max(ParamVersion.version)).where(ParamVersion.building_id == building_id)
    )
    row = ParamVersion(
        building_id=building_id,
        version=int(latest or 0) + 1,
        theta_state={n: float(theta_state[n]) for n in STATE_NAMES},
        theta_cost=None if theta_cost is None else {n: float(theta_cost[n]) for n in COST_NAMES},
        losses=dict(losses) if losses is not None else None,
        identifiability=dict(identifiability) if identifiability is not None else None,
        reason=reason,
        created_ts=now_ts() if created_ts is None else created_ts,
    )
    session.add(row)
    session.flush()
    return row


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
