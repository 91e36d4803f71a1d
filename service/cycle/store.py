"""The cycle's one write transaction: parameter version, building state, plan, run record.

Everything was computed before; this only writes, so the transaction is short and the
readers of ``/action`` (WAL mode on SQLite) are never held up by the solver.
"""

from __future__ import annotations

import logging
from dataclasses import replace
from typing import Any, cast

import numpy as np
from sqlalchemy import Table, update
from sqlalchemy.orm import Session

from controller.resample import HOUR_S
from service.actions import Action, action_from_plan, fallback_action, fallback_schedule
from service.cycle.compute import Decision
from service.cycle.errors import FitError
from service.cycle.explain import explain_context, explain_plan
from service.cycle.inputs import CycleInputs
from service.db.models import CycleRun, Plan
from service.errors import InvalidError
from service.repo._sql import upsert_rows
from service.repo.buildings import get_building, mark_calibrated
from service.repo.params import add_param_version
from service.repo.plans import PlanStep, get_plan, save_plan

log = logging.getLogger("bldgctl.cycle")
_OFF_KW = 1e-4  # planned powers below this are stored as exactly 0


def _store_version(session: Session, building_id: str, d: Decision, now_ts: int) -> int | None:
    nv = d.new_version
    if nv is None:
        return None
    try:
        row = add_param_version(
            session, building_id=building_id, theta_state=nv.theta_state,
            theta_cost=nv.theta_cost, losses=nv.losses, identifiability=nv.identifiability,
            reason=nv.reason, created_ts=now_ts,
        )  # fmt: skip
    except InvalidError as exc:  # the agent keeps θ inside the bounds; never publish otherwise
        fields = "; ".join(f"{e.field} {e.rule}" for e in exc.errors)
        d.error = FitError(f"implausible parameters were not published: {fields}")
        log.error("%s: %s", building_id, d.error)
        d.new_version = None
        return None
    row.learned_until_ts = nv.learned_until_ts
    row.calibration_state = nv.calibration_state
    session.flush()
    return int(row.version)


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
    return {
        "source": "mpc", "setpoint_c": float(x[0]), "p_hp_kw": float(u[0, 0]),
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

    The caller commits. If another cycle learned these hours since they were read (the
    watermark moved), this cycle's learning is dropped rather than applied twice.
    """
    d = decision
    b = get_building(session, building_id=inputs.building_id)
    if d.watermark_ts is not None and b.learned_until_ts != inputs.learned_until_ts:
        log.warning("%s: a concurrent cycle learned these hours first", b.id)
        d.learning["discarded"] = "a concurrent cycle learned these hours first"
        d.new_version, d.watermark_ts, d.rejections, d.calibrated = None, None, None, False
    version = _store_version(session, b.id, d, now_ts)
    if d.watermark_ts is not None:
        b.learned_until_ts = max(d.watermark_ts, b.learned_until_ts or d.watermark_ts)
    if d.rejections is not None:
        b.online_rejections = d.rejections
    if d.calibrated:
        mark_calibrated(session, building_id=b.id)
    used = version if version is not None else d.base_version
    hour = inputs.hour_ts
    if d.error is None:
        plan = _mpc_plan(inputs, d, used, now_ts)
        sources: list[str] | None = list(inputs.forecast.source)
        d.learning["param_version_used"] = used
    else:
        fb = fallback_action(b, at_ts=hour, reason=str(d.error)[:500], session=session)
        plan = {
            "source": "fallback", "setpoint_c": fb.setpoint_c, "p_hp_kw": None, "p_bh_kw": None,
            "steps": list(fb.plan), "reason": fb.reason, "generated_ts": now_ts,
            "param_version": None,
        }  # fmt: skip
        sources = None
        d.learning["fallback_kind"] = d.error.kind
    if version is not None:
        d.learning["new_version"] = version
    save_plan(session, building_id=b.id, hour_ts=hour, **plan)
    session.execute(
        update(Plan)
        .where(Plan.building_id == b.id, Plan.hour_ts == hour)
        .values(forecast_sources=sources)
    )
    run = {
        "building_id": b.id, "hour_ts": hour, "started_ts": started_ts, "finished_ts": now_ts,
        "source": plan["source"], "reason": plan["reason"][:500],
        "param_version": plan["param_version"],
        "phases": {k: round(v, 6) for k, v in phases.items()}, "learning": _jsonable(d.learning),
    }  # fmt: skip
    upsert_rows(session, cast(Table, CycleRun.__table__), [run], keys=("building_id", "hour_ts"))
    session.flush()
    row = get_plan(session, building_id=b.id, hour_ts=hour)
    assert row is not None
    schedule = fallback_schedule(session, building=b, at_ts=hour)
    return replace(action_from_plan(row), fallback_schedule=schedule), plan["param_version"]


def _jsonable(value: Any) -> Any:
    """JSON-safe copy: NaN and ±inf become None, tuples lists."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value
