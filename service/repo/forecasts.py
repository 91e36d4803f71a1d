"""Weather forecasts per hour, and the 24-hour window the hourly cycle plans with."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Table, select
from sqlalchemy.orm import Session

from controller.resample import HOUR_S
from service.db.models import Forecast, TelemetryHourly
from service.db.session import now_ts
from service.repo._sql import upsert_rows

DAY_S = 24 * HOUR_S
_F = cast(Table, Forecast.__table__)
_H = cast(Table, TelemetryHourly.__table__)

#: An hour of forecast: (hour start epoch s, outdoor °C, irradiance W/m²).
ForecastHour = tuple[int, float, float]


def store_forecast(
    session: Session,
    *,
    building_id: str,
    hours: Sequence[ForecastHour],
    issued_ts: int | None = None,
    provider: str = "posted",
) -> int:
    """Store hourly forecasts; per hour, the newest issue wins (ties: the later write).

    Returns the number of hours given (older issues than the stored one leave it as is).
    """
    issued = now_ts() if issued_ts is None else issued_ts
    rows = [
        {
            "building_id": building_id,
            "hour_ts": int(h) // HOUR_S * HOUR_S,
            "t_out_c": float(t),
            "q_sol_wm2": float(q),
            "issued_ts": issued,
            "provider": provider,
        }
        for h, t, q in hours
    ]
    upsert_rows(session, _F, rows, keys=("building_id", "hour_ts"), where_newer="issued_ts")
    session.flush()
    return len(rows)


@dataclass(frozen=True)
class ForecastWindow:
    """Weather for the hours [at, at + 24 h) and where each hour came from.

    ``source[i]`` is ``forecast`` (a stored forecast), ``persistence`` (the same hour of an
    earlier day from hourly telemetry) or ``missing`` (neither; values NaN).
    """

    hour_ts: NDArray[np.int64]
    t_out_c: NDArray[np.float64]
    q_sol_wm2: NDArray[np.float64]
    source: tuple[str, ...]

    @property
    def overall_source(self) -> str:
        """The common source of every hour, or ``mixed``."""
        kinds = set(self.source)
        return kinds.pop() if len(kinds) == 1 else "mixed"

    @property
    def complete(self) -> bool:
        return "missing" not in self.source


def forecast_window(
    session: Session,
    *,
    building_id: str,
    at_ts: int,
    hours: int = 24,
    max_days_back: int = 7,
) -> ForecastWindow:
    """The forecast for [at, at + hours·1 h) with ``at`` floored to the hour.

    Each hour without a stored forecast falls back to persistence: the same hour of the
    previous day from hourly telemetry, or of the nearest earlier day (up to
    ``max_days_back``) when that hour is missing.
    """
    start = int(at_ts) // HOUR_S * HOUR_S
    grid = start + HOUR_S * np.arange(hours, dtype=np.int64)
    stored = {
        int(h): (t, q)
        for h, t, q in session.execute(
            select(_F.c.hour_ts, _F.c.t_out_c, _F.c.q_sol_wm2).where(
                _F.c.building_id == building_id,
                _F.c.hour_ts >= start,
                _F.c.hour_ts < start + hours * HOUR_S,
            )
        )
    }
    past = {
        int(h): (t, q)
        for h, t, q in session.execute(
            select(_H.c.hour_ts, _H.c.t_out_c, _H.c.q_sol_wm2).where(
                _H.c.building_id == building_id,
                _H.c.hour_ts >= start - max_days_back * DAY_S,
                _H.c.hour_ts < start + hours * HOUR_S - DAY_S,
                _H.c.missing.is_(False),
            )
        )
        if t is not None and q is not None
    }
    t_out = np.full(hours, np.nan)
    q_sol = np.full(hours, np.nan)
    source: list[str] = []
    for i, hour in enumerate(grid.tolist()):
        if hour in stored:
            t_out[i], q_sol[i] = stored[hour]
            source.append("forecast")
            continue
        for days in range(1, max_days_back + 1):
            earlier = past.get(hour - days * DAY_S)
            if earlier is not None:
                t_out[i], q_sol[i] = earlier
                source.append("persistence")
                break
        else:
            source.append("missing")
    return ForecastWindow(hour_ts=grid, t_out_c=t_out, q_sol_wm2=q_sol, source=tuple(source))
