"""The next 24 hours as the gateway gets them (``/action``), with the comfort target.

A fallback plan leaves the powers to the thermostat (nulls) and its ``t_in_c`` are the
schedule's setpoints; an MPC plan's ``t_in_c`` is the predicted indoor temperature at the
end of each hour.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from service.actions import current_action
from service.core.timeutil import iso
from service.dashboard.series import local_hours
from service.db.models import Building
from service.repo.telemetry import get_samples, sample_span


def plan_view(
    session: Session, *, building: Building, at_ts: int, carry_over_h: int
) -> dict[str, Any]:
    """Columnar plan valid at ``at_ts`` (as ``/action`` serves it, with the same
    ``carry_over_h``): ``ts`` (hour starts, epoch s), ``t_in_c``, ``target_c``,
    ``p_hp_kw``, ``p_bh_kw`` (kW; None: left to the thermostat)."""
    action = current_action(session, building=building, at_ts=at_ts, carry_over_h=carry_over_h)
    ts = np.array([s.ts for s in action.plan], dtype=np.int64)
    targets = local_hours(building, ts).target_c.tolist()
    return {
        "building_id": building.id,
        "name": building.name,
        "timezone": building.timezone,
        "source": action.source,
        "reason": action.reason,
        "setpoint_c": action.setpoint_c,
        "hvac_mode": action.hvac_mode,
        "generated_at": iso(action.generated_at),
        "valid_from": iso(action.valid_from),
        "valid_until": iso(action.valid_until),
        "param_version": action.param_version,
        "ts": ts.tolist(),
        "t_in_c": [s.t_in_c for s in action.plan],
        "target_c": targets,
        "p_hp_kw": [s.p_hp_kw for s in action.plan],
        "p_bh_kw": [s.p_bh_kw for s in action.plan],
        "w_c_usd_per_degc_h": building.w_c,
        "w_e_usd_per_kwh": building.w_e,
        "w_d_usd_per_kw": building.w_d,
        "calibration_needed": bool(building.calibration_needed),
        "p_hp_max_kw": building.p_hp_max_kw,
        "p_bh_max_kw": building.p_bh_max_kw,
        **home_settings(building),
        **indoor_now(session, building_id=building.id),
    }


def home_settings(building: Building) -> dict[str, Any]:
    """The settings a homeowner may change, as the page shows them: the comfort schedule
    (°C per local hour), the comfort band half-width (°C) and the comfort floor
    ``min_indoor_c`` (°C; None where unset or where this daemon has no such setting)."""
    return {
        "comfort_schedule_c": [float(v) for v in building.comfort_schedule_c],
        "comfort_band_c": float(building.comfort_band_c or 0.0),
        "min_indoor_c": getattr(building, "min_indoor_c", None),
    }


def indoor_now(session: Session, *, building_id: str) -> dict[str, Any]:
    """The newest stored indoor and outdoor temperature (°C) and when they were read."""
    span = sample_span(session, building_id=building_id)
    if span is None:
        return {"t_in_now_c": None, "t_out_now_c": None, "sample_at": None}
    sample = get_samples(session, building_id=building_id, start_ts=span[1], end_ts=span[1] + 1)
    if not sample:
        return {"t_in_now_c": None, "t_out_now_c": None, "sample_at": None}
    return {"t_in_now_c": sample[0][1], "t_out_now_c": sample[0][2], "sample_at": iso(span[1])}
