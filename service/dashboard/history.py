"""Parameter history (θ_state with bounds and identifiability, θ_cost) and fallback events.

Both are read-only views of stored rows, shaped for charts: columnar arrays that share the
index of the parameter versions, and spans of hours in which the gateway did not get an
MPC plan.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from controller.model.params import COST_NAMES, STATE_NAMES, STATE_UNITS, ParamBounds
from controller.units import HOUR_S
from service.core.timeutil import iso
from service.db.models import Building, ParamVersion, Plan
from service.repo.params import list_param_versions
from service.repo.telemetry import sample_span

COST_UNITS = {"O": "1/°C²", "R1": "1/kW²", "R2": "1/kW²"}
NO_PLAN_REASON = "no plan stored for these hours: /action served the comfort-schedule fallback"


def _ident_entry(version: ParamVersion, name: str) -> dict[str, Any]:
    """The stored identifiability of one parameter (``{}`` when not recorded)."""
    ident = version.identifiability or {}
    entry = ident.get(name) if isinstance(ident, dict) else None
    return entry if isinstance(entry, dict) else {}


def param_history(session: Session, *, building_id: str, limit: int) -> dict[str, Any]:
    """The newest ``limit`` parameter versions, oldest first, as columns per parameter.

    ``theta_state[name]`` holds ``value``, ``rel_se`` (None: not determined or not
    recorded), ``identified`` and ``at_bound`` (None: not recorded) per version, with the
    parameter's ``unit`` and physical ``bounds``; ``theta_cost[name]`` the values (None
    where a version has no θ_cost).
    """
    rows = list_param_versions(session, building_id=building_id, limit=limit)[::-1]
    ranges = ParamBounds().ranges
    state: dict[str, Any] = {}
    for name in STATE_NAMES:
        entries = [_ident_entry(v, name) for v in rows]
        state[name] = {
            "unit": STATE_UNITS[name],
            "bounds": list(ranges[name]),
            "value": [float(v.theta_state[name]) for v in rows],
            "rel_se": [e.get("rel_se") for e in entries],
            "identified": [e.get("identified") for e in entries],
            "at_bound": [e.get("at_bound") for e in entries],
        }
    cost = {
        name: {
            "unit": COST_UNITS[name],
            "value": [None if v.theta_cost is None else float(v.theta_cost[name]) for v in rows],
        }
        for name in COST_NAMES
    }
    summary = None
    if rows and isinstance(rows[-1].identifiability, dict):
        text = rows[-1].identifiability.get("summary")
        summary = text if isinstance(text, str) else None
    return {
        "building_id": building_id,
        "versions": [
            {"version": v.version, "ts": v.created_ts, "at": iso(v.created_ts), "reason": v.reason}
            for v in rows
        ],
        "theta_state": state,
        "theta_cost": cost,
        "identifiability_summary": summary,
    }


def _span(kind: str, start: int, end: int, reason: str) -> dict[str, Any]:
    return {
        "kind": kind,
        "from": iso(start),
        "to": iso(end),
        "from_ts": start,
        "hours": (end - start) // HOUR_S,
        "reason": reason,
    }


def history_start_ts(session: Session, building: Building) -> int:
    """The hour (epoch s) the building's history begins: its creation, or its first stored
    sample or plan if that is earlier."""
    first_plan = session.scalar(
        select(func.min(Plan.hour_ts)).where(Plan.building_id == building.id)
    )
    span = sample_span(session, building_id=building.id)
    starts = [int(building.created_ts)]
    starts += [] if first_plan is None else [int(first_plan)]
    starts += [] if span is None else [span[0]]
    return min(starts) // HOUR_S * HOUR_S


def fallback_events(
    session: Session, *, building: Building, start_ts: int, end_ts: int
) -> dict[str, Any]:
    """Hours in [start_ts, end_ts) without an MPC plan, merged into spans, newest first.

    ``kind`` is ``fallback`` (the cycle stored a fallback plan, with its reason) or
    ``no-plan`` (nothing stored for the hour, so ``/action`` answered with the fallback).
    Hours before the building's history begins are not counted: its creation, or its
    first stored sample or plan where that is earlier (history posted or replayed from
    before the building was created, as in the demo, whose clock is simulated).
    """
    first = max(start_ts, history_start_ts(session, building)) // HOUR_S * HOUR_S
    end = -(-end_ts // HOUR_S) * HOUR_S
    stmt = select(Plan.hour_ts, Plan.source, Plan.reason).where(
        Plan.building_id == building.id, Plan.hour_ts >= first, Plan.hour_ts < end
    )
    plans = {int(h): (s, r) for h, s, r in session.execute(stmt)}
    events: list[dict[str, Any]] = []
    current: tuple[str, str] | None = None
    span_start = first
    mpc_hours = 0
    for hour in range(first, end, HOUR_S):
        source, reason = plans.get(hour, ("none", NO_PLAN_REASON))
        mpc_hours += source == "mpc"
        kind = "fallback" if source == "fallback" else "no-plan"
        key = None if source == "mpc" else (kind, reason)
        if key != current:
            if current is not None:
                events.append(_span(current[0], span_start, hour, current[1]))
            current, span_start = key, hour
    if current is not None:
        events.append(_span(current[0], span_start, end, current[1]))
    total = max(0, (end - first) // HOUR_S)
    return {
        "building_id": building.id,
        "from": iso(first),
        "to": iso(end),
        "hours": total,
        "mpc_hours": mpc_hours,
        "fallback_hours": total - mpc_hours,
        "events": events[::-1],
    }
