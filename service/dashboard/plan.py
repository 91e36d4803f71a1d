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
    }
