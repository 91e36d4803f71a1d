"""Plans: the action and 24-hour plan per (building, hour), written by the hourly cycle."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, cast

from sqlalchemy import Table, select
from sqlalchemy.orm import Session

from controller.units import HOUR_S
from service.core.errors import InvalidError
from service.db.models import Plan
from service.db.session import now_ts
from service.repo._sql import id_in, id_slices, upsert_rows

SOURCES = ("mpc", "fallback")


@dataclass(frozen=True)
class PlanStep:
    """One planned hour: start (epoch s), powers (kW; None: left to the thermostat), T_in (°C)."""

    ts: int
    p_hp_kw: float | None
    p_bh_kw: float | None
    t_in_c: float


def plan_row(
    *,
    building_id: str,
    hour_ts: int,
    source: str,
    setpoint_c: float,
    p_hp_kw: float | None,
    p_bh_kw: float | None,
    steps: Sequence[PlanStep],
    reason: str,
    generated_ts: int | None = None,
    param_version: int | None = None,
    forecast_sources: Sequence[str] | None = None,
) -> dict[str, Any]:
    """The checked column values of a plan row (InvalidError for a bad source, an
    hour_ts that does not start an hour or a non-finite setpoint)."""
    if source not in SOURCES:
        raise InvalidError(f"plan source must be one of {SOURCES}, got {source!r}")
    if hour_ts % HOUR_S:
        raise InvalidError(f"hour_ts must be the start of an hour, got {hour_ts}")
    if not math.isfinite(setpoint_c):
        raise InvalidError("setpoint_c must be finite")
    return {
        "building_id": building_id,
        "hour_ts": int(hour_ts),
        "source": source,
        "setpoint_c": float(setpoint_c),
        "p_hp_kw": p_hp_kw,
        "p_bh_kw": p_bh_kw,
        # Not dataclasses.asdict: its recursive deep copy costs more than the upsert.
        "steps": [
            {"ts": s.ts, "p_hp_kw": s.p_hp_kw, "p_bh_kw": s.p_bh_kw, "t_in_c": s.t_in_c}
            for s in steps
        ],
        "reason": reason,
        "param_version": param_version,
        "generated_ts": now_ts() if generated_ts is None else generated_ts,
        "forecast_sources": None if forecast_sources is None else list(forecast_sources),
    }


def save_plan(
    session: Session,
    *,
    building_id: str,
    hour_ts: int,
    source: str,
    setpoint_c: float,
    p_hp_kw: float | None,
    p_bh_kw: float | None,
    steps: Sequence[PlanStep],
    reason: str,
    generated_ts: int | None = None,
    param_version: int | None = None,
) -> None:
    """Store the plan for the hour starting at ``hour_ts``, replacing an earlier one."""
    row = plan_row(
        building_id=building_id, hour_ts=hour_ts, source=source, setpoint_c=setpoint_c,
        p_hp_kw=p_hp_kw, p_bh_kw=p_bh_kw, steps=steps, reason=reason,
        generated_ts=generated_ts, param_version=param_version,
    )  # fmt: skip
    row.pop("forecast_sources")  # an API-stored plan leaves the column as it was
    save_plans(session, rows=[row])


def save_plans(session: Session, *, rows: Sequence[Mapping[str, Any]]) -> None:
    """Upsert plan rows (:func:`plan_row`) keyed by (building, hour) in one executemany:
    re-running an hour replaces its plan."""
    upsert_rows(
        session, cast(Table, Plan.__table__), [dict(r) for r in rows],
        keys=("building_id", "hour_ts"),
    )  # fmt: skip
    session.flush()


def get_plan(session: Session, *, building_id: str, hour_ts: int) -> Plan | None:
    """The stored plan for the hour containing ``hour_ts``, None when there is none."""
    plan = session.get(Plan, (building_id, int(hour_ts) // HOUR_S * HOUR_S))
    if plan is not None:
        # An upsert bypasses the identity map; make sure a replaced row is read fresh.
        session.refresh(plan)
    return plan


def get_plans(session: Session, *, building_ids: Sequence[str], hour_ts: int) -> dict[str, Plan]:
    """The stored plans of many buildings for the hour containing ``hour_ts`` (absent:
    none), in one statement, read fresh (``populate_existing``) as :func:`get_plan`."""
    hour = int(hour_ts) // HOUR_S * HOUR_S
    out: dict[str, Plan] = {}
    for part in id_slices(list(dict.fromkeys(building_ids))):
        stmt = (
            select(Plan)
            .where(id_in(session, Plan.building_id, part), Plan.hour_ts == hour)
            .execution_options(populate_existing=True)
        )
        for plan in session.scalars(stmt):
            out[plan.building_id] = plan
    return out


def latest_plan_covering(
    session: Session, *, building_id: str, hour_ts: int, max_age_h: int
) -> Plan | None:
    """The newest MPC plan made for one of the ``max_age_h`` hours before ``hour_ts``.

    Its 24-hour horizon covers ``hour_ts``; /action carries it over while the cycle for
    ``hour_ts`` itself has not run yet (it runs a few minutes into the hour).
    """
    hour = int(hour_ts) // HOUR_S * HOUR_S
    if max_age_h <= 0:
        return None
    stmt = (
        select(Plan)
        .where(
            Plan.building_id == building_id,
            Plan.source == "mpc",
            Plan.hour_ts < hour,
            Plan.hour_ts >= hour - max_age_h * HOUR_S,
        )
        .order_by(Plan.hour_ts.desc())
        .limit(1)
    )
    return session.scalar(stmt)
