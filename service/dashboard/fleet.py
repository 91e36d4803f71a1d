"""The fleet table: per building, how fresh its data are and what the controller is doing.

A few grouped queries serve the whole table (not several per building), so the page
stays quick for a large fleet.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import func, select, tuple_
from sqlalchemy.orm import Session

from controller.model.params import STATE_NAMES
from controller.units import HOUR_S
from service.core.timeutil import iso
from service.db.models import Building, ParamVersion, Plan, Telemetry
from service.repo.params import check_theta_state

#: Data count as fresh while the newest sample is at most this old (three 5-minute posts).
FRESH_S = 900


def _latest_sample_ts(session: Session, ids: list[str]) -> dict[str, int]:
    stmt = (
        select(Telemetry.building_id, func.max(Telemetry.ts))
        .where(Telemetry.building_id.in_(ids))
        .group_by(Telemetry.building_id)
    )
    return {b: int(ts) for b, ts in session.execute(stmt)}


def _latest_plans(session: Session, ids: list[str]) -> dict[str, Plan]:
    newest = (
        select(Plan.building_id, func.max(Plan.generated_ts).label("g"))
        .where(Plan.building_id.in_(ids))
        .group_by(Plan.building_id)
        .subquery()
    )
    stmt = select(Plan).where(
        tuple_(Plan.building_id, Plan.generated_ts).in_(select(newest.c.building_id, newest.c.g))
    )
    out: dict[str, Plan] = {}
    for plan in session.scalars(stmt.order_by(Plan.hour_ts)):
        out[plan.building_id] = plan  # ties on generated_ts: the latest hour wins
    return out


def _plans_at(session: Session, ids: list[str], hour_ts: int) -> dict[str, Plan]:
    stmt = select(Plan).where(Plan.building_id.in_(ids), Plan.hour_ts == hour_ts)
    return {p.building_id: p for p in session.scalars(stmt)}


def _latest_params(session: Session, ids: list[str]) -> dict[str, ParamVersion]:
    newest = (
        select(ParamVersion.building_id, func.max(ParamVersion.version).label("v"))
        .where(ParamVersion.building_id.in_(ids))
        .group_by(ParamVersion.building_id)
        .subquery()
    )
    stmt = select(ParamVersion).where(
        tuple_(ParamVersion.building_id, ParamVersion.version).in_(
            select(newest.c.building_id, newest.c.v)
        )
    )
    return {v.building_id: v for v in session.scalars(stmt)}


def plausibility(version: ParamVersion | None) -> dict[str, Any]:
    """Whether θ_state lies within the physical bounds, and which parameters are weak."""
    if version is None:
        return {"param_version": None, "plausible": None, "violations": [], "at_bound": [],
                "not_identified": []}  # fmt: skip
    ident = version.identifiability if isinstance(version.identifiability, dict) else {}
    flags: dict[str, dict[str, Any]] = {
        n: e for n in STATE_NAMES if isinstance(e := ident.get(n), dict)
    }
    errors = check_theta_state(version.theta_state)
    return {
        "param_version": version.version,
        "plausible": not errors,
        "violations": [f"{e.field}: {e.rule}" for e in errors],
        "at_bound": [n for n, e in flags.items() if e.get("at_bound")],
        "not_identified": [n for n, e in flags.items() if e.get("identified") is False],
    }


def fleet_rows(
    session: Session, buildings: Sequence[Building], *, now_ts: int
) -> list[dict[str, Any]]:
    """One row per building: data freshness, last cycle, current source, plausibility."""
    ids = [b.id for b in buildings]
    samples = _latest_sample_ts(session, ids)
    plans = _latest_plans(session, ids)
    params = _latest_params(session, ids)
    hour = now_ts // HOUR_S * HOUR_S
    now_plans = _plans_at(session, ids, hour)
    rows = []
    for b in buildings:
        last = samples.get(b.id)
        plan = plans.get(b.id)
        now_plan = now_plans.get(b.id)
        rows.append(
            {
                "id": b.id,
                "name": b.name,
                "timezone": b.timezone,
                "last_sample_at": None if last is None else iso(last),
                "data_age_s": None if last is None else max(0, now_ts - last),
                "fresh": last is not None and now_ts - last <= FRESH_S,
                "last_cycle": None
                if plan is None
                else {
                    "hour": iso(plan.hour_ts),
                    "generated_at": iso(plan.generated_ts),
                    "source": plan.source,
                    "reason": plan.reason,
                },
                # What /action serves now: the stored plan's source, else the fallback.
                "source_now": "fallback" if now_plan is None else now_plan.source,
                "reason_now": f"no plan stored for the hour starting {iso(hour)}"
                if now_plan is None
                else now_plan.reason,
                "w_c_usd_per_degc_h": b.w_c,
                "calibration_needed": bool(b.calibration_needed),
                **plausibility(params.get(b.id)),
            }
        )
    return rows
