r"""Hourly telemetry against the comfort target, and its Eq. 7 KPIs, for the dashboard.

Everything is read from the stored hourly rows (:func:`service.repo.telemetry.get_hourly`).
For an hour :math:`h` with mean indoor temperature :math:`\bar T_h`, comfort-schedule
target :math:`x_h` (the setpoint of the building's local clock hour, constant over the
hour) and mean powers :math:`\bar P_{HP,h}, \bar P_{BH,h}` (kW, i.e. kWh in that hour),
the KPIs over the covered hours :math:`\mathcal H` (missing hours are left out, never
filled in) are those of :func:`controller.kpis.kpis_from_series` at :math:`\Delta t = 1`
h with each hour's mean temperature standing in for the temperature after the step:

.. math::

    E = \sum_{h\in\mathcal H} (\bar P_{HP,h} + \bar P_{BH,h}), \qquad
    D = \sum_{h\in\mathcal H} |\bar T_h - x_h|, \qquad
    J = w_e E + w_c D + w_d \sum_{days} \max_{h \in day} (\bar P_{HP,h} + \bar P_{BH,h}),

with the building's current prices :math:`w_e` ($/kWh), :math:`w_c` ($/°C/h) and
:math:`w_d` ($/kW), and days the building's local calendar days.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from controller.kpis import CostWeights, kpis_from_series
from controller.resample import CHANNELS, HourlySeries
from controller.units import HOUR_S
from service.core.timeutil import iso
from service.db.models import Building
from service.repo.telemetry import get_hourly
from service.schedule import schedule_value_c

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LocalHours:
    """Per hour (H,): the comfort target (°C) and the local clock time (hours since epoch)."""

    target_c: FloatArray
    local_t_h: FloatArray


def local_hours(building: Building, hour_ts: NDArray[np.int64]) -> LocalHours:
    """Targets and local clock times of the hours starting at ``hour_ts`` (epoch s)."""
    zone = ZoneInfo(building.timezone)
    schedule = building.comfort_schedule_c
    target = np.empty(hour_ts.shape[0])
    local = np.empty(hour_ts.shape[0])
    for i, ts in enumerate(hour_ts.tolist()):
        moment = datetime.fromtimestamp(ts, UTC).astimezone(zone)
        offset = moment.utcoffset()
        target[i] = schedule_value_c(schedule, moment.weekday(), moment.hour)
        local[i] = (ts + (offset.total_seconds() if offset else 0.0)) / HOUR_S
    return LocalHours(target_c=target, local_t_h=local)


def _nullable(values: FloatArray) -> list[float | None]:
    return [None if v != v else round(float(v), 4) for v in values.tolist()]


def weights_of(building: Building) -> CostWeights:
    """The building's current prices as Eq. 7 weights."""
    return CostWeights(w_e=float(building.w_e), w_c=float(building.w_c), w_d=float(building.w_d))


def hourly_kpis(
    hourly: HourlySeries, hours: LocalHours, weights: CostWeights
) -> dict[str, Any] | None:
    """The KPIs of the module docstring over the covered hours; None when none is covered."""
    keep = ~hourly.missing
    if not keep.any():
        return None
    col = {name: hourly.values[keep, j] for j, name in enumerate(CHANNELS)}
    starts = hours.local_t_h[keep]
    # N+1 boundaries: element 0 is never read (kpis_from_series scores T after each step).
    t_h = np.append(starts, starts[-1] + 1.0)
    t_in = np.insert(col["t_in_c"], 0, col["t_in_c"][0])
    target = np.insert(hours.target_c[keep], 0, hours.target_c[keep][0])
    kpis = kpis_from_series(t_h, t_in, target, col["p_hp_kw"], col["p_bh_kw"], 1.0, weights)
    covered = hourly.hour_ts[keep]
    return {
        "from": iso(int(covered[0])),
        "to": iso(int(covered[-1]) + HOUR_S),
        "hours": int(keep.sum()),
        "hours_missing": int((~keep).sum()),
        **{k: round(v, 6) for k, v in kpis.to_dict().items()},
        "weights": weights.to_dict(),
    }


def telemetry_window(
    session: Session, *, building: Building, start_ts: int, end_ts: int
) -> dict[str, Any]:
    """Columnar hourly series for [start_ts, end_ts) (hours; nulls where missing).

    Arrays share the index of ``ts`` (hour starts, epoch s): ``t_in_c``, ``t_out_c``,
    ``q_sol_wm2``, ``p_hp_kw``, ``p_bh_kw``, ``target_c``, ``coverage``.
    """
    hourly = get_hourly(session, building_id=building.id, start_ts=start_ts, end_ts=end_ts)
    hours = local_hours(building, hourly.hour_ts)
    out: dict[str, Any] = {
        "building_id": building.id,
        "timezone": building.timezone,
        "from": iso(int(hourly.hour_ts[0])) if hourly.hour_ts.size else iso(start_ts),
        "to": iso(int(hourly.hour_ts[-1]) + HOUR_S) if hourly.hour_ts.size else iso(end_ts),
        "ts": hourly.hour_ts.tolist(),
    }
    for j, name in enumerate(CHANNELS):
        out[name] = _nullable(hourly.values[:, j])
    out["target_c"] = _nullable(hours.target_c)
    out["coverage"] = [round(float(c), 4) for c in hourly.coverage.tolist()]
    return out


def kpis_between(
    session: Session, *, building: Building, start_ts: int, end_ts: int
) -> dict[str, Any] | None:
    """The KPIs over the stored hours in [start_ts, end_ts); None without covered hours."""
    hourly = get_hourly(session, building_id=building.id, start_ts=start_ts, end_ts=end_ts)
    return hourly_kpis(hourly, local_hours(building, hourly.hour_ts), weights_of(building))
