"""The cycle's one write transaction: parameter versions, building state, plans, run
records, for one building or a whole chunk with the same statements.

Everything was computed before; this only writes, so the transaction is short and the
readers of ``/action`` (WAL mode on SQLite) are never held up by the solver.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any, cast

import numpy as np
from sqlalchemy import Table
from sqlalchemy.orm import Session

from controller.setpoint import SetpointConfig, hour_setpoint
from controller.units import HOUR_S
from service.actions import (
    Action,
    action_from_plan,
    fallback_action,
    fallback_schedule,
    fallback_span,
    with_fallback_schedule,
)
from service.core.errors import InvalidError, NotFoundError
from service.cycle.errors import FitError
from service.cycle.hour_inputs import CycleInputs
from service.cycle.planning.decision import Decision, NewVersion
from service.cycle.planning.explain import explain_context, explain_plan
from service.db.models import CycleRun, Plan
from service.repo._sql import upsert_rows
from service.repo.buildings import get_buildings, set_calibrated
from service.repo.forecasts import forecast_windows
from service.repo.home import min_indoor_of, overrides_many
from service.repo.params import (
    add_param_versions,
    check_param_version,
    latest_version_numbers,
    version_row,
)
from service.repo.plans import PlanStep, plan_row, save_plans

log = logging.getLogger("bldgctl.cycle")
_OFF_KW = 1e-4  # planned powers below this are stored as exactly 0


def _mpc_plan(inputs: CycleInputs, d: Decision, version: int | None, now_ts: int) -> dict[str, Any]:
    assert d.x_c is not None and d.u_kw is not None and inputs.x0_c is not None
    u = np.where(d.u_kw < _OFF_KW, 0.0, np.round(d.u_kw, 4))
    x = np.round(d.x_c, 3)
    hour = inputs.hour_ts
    steps = [
        PlanStep(hour + k * HOUR_S, float(u[k, 0]), float(u[k, 1]), float(x[k]))
        for k in range(len(x))
    ]
    persistence = sum(1 for s in inputs.forecast.source if s == "persistence")
    reason = explain_plan(
        hour_ts=hour, x_c=x, u_kw=u, target_c=inputs.plan_target_c, x0_c=inputs.x0_c,
        p_hp_max_kw=inputs.u_max_kw[0], timezone=inputs.timezone, persistence_hours=persistence,
        **explain_context(inputs),
    )  # fmt: skip
    # The setpoint a thermostat needs to realise the first hour (rounded in /action).
    served = hour_setpoint(
        inputs.x0_c, float(x[0]), float(u[0, 0]), float(u[0, 1]), *inputs.u_max_kw,
        SetpointConfig(step_c=0.0),
    )  # fmt: skip
    reason = reason[:-1] + "; " + served.describe_mode() + "."
    return {
        "source": "mpc", "setpoint_c": round(served.setpoint_c, 3), "p_hp_kw": float(u[0, 0]),
        "p_bh_kw": float(u[0, 1]), "steps": steps, "reason": reason,
        "generated_ts": now_ts, "param_version": version,
    }  # fmt: skip


def write_cycle(
    session: Session,
    *,
    inputs: CycleInputs,
    decision: Decision,
    started_ts: int,
    now_ts: int,
    phases: dict[str, float],
) -> tuple[Action, int | None]:
    """Store the outcome of one cycle; returns the hour's action and the version used.

    :func:`write_cycles` of one. The caller commits.
    """
    (out,) = write_cycles(
        session, items=[(inputs, decision)], started_ts=started_ts, now_ts=now_ts,
        phases=phases,
    )  # fmt: skip
    return out


def write_cycles(
    session: Session,
    *,
    items: Sequence[tuple[CycleInputs, Decision]],
    started_ts: int,
    now_ts: int,
    phases: dict[str, float],
) -> list[tuple[Action, int | None]]:
    """Store the outcomes of one hour's cycles of many buildings (all for the same
    hour); returns each one's action and the version used, in order.

    A fixed number of statements whatever the number of buildings: the buildings, the
    new versions' numbers and rows, the buildings' new state (the ORM's executemany
    per set of changed columns), the hour's overrides and, for backup lockouts, its
    weather, the plans and the run rows (upserts keyed by building and hour: re-running
    an hour replaces them). The caller commits, and retries one by one should this fail.

    If another cycle learned a building's hours since they were read (its watermark
    moved), that building's learning is dropped rather than applied twice.
    """
    if not items:
        return []
    hours = {i.hour_ts for i, _ in items}
    if len(hours) != 1:
        raise ValueError(f"write_cycles: one hour at a time, got {sorted(hours)}")
    hour = hours.pop()
    ids = [i.building_id for i, _ in items]
    buildings = get_buildings(session, building_ids=ids)
    for bid in ids:
        if bid not in buildings:
            raise NotFoundError(f"building {bid!r} does not exist")
    for inputs, d in items:
        b = buildings[inputs.building_id]
        if d.watermark_ts is not None and b.learned_until_ts != inputs.learned_until_ts:
            log.warning("%s: a concurrent cycle learned these hours first", b.id)
            d.learning["discarded"] = "a concurrent cycle learned these hours first"
            d.new_version, d.watermark_ts, d.rejections, d.calibrated = None, None, None, False
    versions = _store_versions(session, items, now_ts)
    for inputs, d in items:  # the ORM flushes these as one executemany per column set
        b = buildings[inputs.building_id]
        if d.watermark_ts is not None:
            b.learned_until_ts = max(d.watermark_ts, b.learned_until_ts or d.watermark_ts)
        if d.rejections is not None:
            b.online_rejections = d.rejections
        if d.calibrated:
            set_calibrated(b)
    lo, hi = fallback_span(hour)
    ov = overrides_many(session, building_ids=ids, start_ts=lo, end_ts=hi)
    locked = [bid for bid in ids if buildings[bid].bh_lockout_above_c is not None]
    weather = forecast_windows(session, building_ids=locked, at_ts=hour) if locked else {}
    plans: list[dict[str, Any]] = []
    for inputs, d in items:
        b = buildings[inputs.building_id]
        version = versions.get(b.id)
        used = version if version is not None else d.base_version
        if d.error is None:
            plan = _mpc_plan(inputs, d, used, now_ts)
            sources: list[str] | None = list(inputs.forecast.source)
            d.learning["param_version_used"] = used
        else:
            fb = fallback_action(b, at_ts=hour, reason=str(d.error)[:500], ov=ov[b.id])
            plan = {
                "source": "fallback", "setpoint_c": fb.setpoint_c, "p_hp_kw": None,
                "p_bh_kw": None, "steps": list(fb.plan), "reason": fb.reason,
                "generated_ts": now_ts, "param_version": None,
            }  # fmt: skip
            sources = None
            d.learning["fallback_kind"] = d.error.kind
        if version is not None:
            d.learning["new_version"] = version
        plans.append(plan_row(building_id=b.id, hour_ts=hour, forecast_sources=sources, **plan))
    save_plans(session, rows=plans)
    runs = [
        {
            "building_id": p["building_id"], "hour_ts": hour, "started_ts": started_ts,
            "finished_ts": now_ts, "source": p["source"], "reason": p["reason"][:500],
            "param_version": p["param_version"],
            "phases": {k: round(v, 6) for k, v in phases.items()},
            "learning": _jsonable(d.learning),
        }
        for p, (_, d) in zip(plans, items, strict=True)
    ]  # fmt: skip
    upsert_rows(session, cast(Table, CycleRun.__table__), runs, keys=("building_id", "hour_ts"))
    session.flush()
    out = []
    for p in plans:
        b = buildings[p["building_id"]]
        fc = weather.get(b.id)
        schedule = fallback_schedule(
            session, building=b, at_ts=hour, ov=ov[b.id],
            t_out_c=None if fc is None else fc.t_out_c,
        )  # fmt: skip
        # As stored: what /action reads back.
        action = action_from_plan(Plan(**p), min_indoor_of(b))
        out.append((with_fallback_schedule(action, schedule), p["param_version"]))
    return out


def _store_versions(
    session: Session, items: Sequence[tuple[CycleInputs, Decision]], now_ts: int
) -> dict[str, int]:
    """Append each new version (checked: an implausible one is not published, and its
    building falls back); the new version number by building."""
    todo: list[tuple[str, NewVersion]] = []
    for inputs, d in items:
        nv = d.new_version
        if nv is None:
            continue
        try:
            check_param_version(nv.theta_state, nv.theta_cost)
        except InvalidError as exc:  # the agent keeps θ inside the bounds; never publish otherwise
            fields = "; ".join(f"{e.field} {e.rule}" for e in exc.errors)
            d.error = FitError(f"implausible parameters were not published: {fields}")
            log.error("%s: %s", inputs.building_id, d.error)
            d.new_version = None
            continue
        todo.append((inputs.building_id, nv))
    if not todo:
        return {}
    latest = latest_version_numbers(session, building_ids=[b for b, _ in todo])
    rows = [
        version_row(
            building_id=b,
            version=latest[b] + 1,
            theta_state=nv.theta_state,
            theta_cost=nv.theta_cost,
            losses=nv.losses,
            identifiability=nv.identifiability,
            reason=nv.reason,
            created_ts=now_ts,
            learned_until_ts=nv.learned_until_ts,
            calibration_state=nv.calibration_state,
        )
        for b, nv in todo
    ]
    add_param_versions(session, rows=rows)
    return {r["building_id"]: int(r["version"]) for r in rows}


def _jsonable(value: Any) -> Any:
    """JSON-safe copy: NaN and ±inf become None, tuples lists."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value
