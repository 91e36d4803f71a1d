"""Weather forecasts per hour, and the 24-hour window the hourly cycle plans with."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Table, select
from sqlalchemy.orm import Session

from controller.units import HOUR_S
from service.db.models import Forecast, TelemetryHourly
from service.db.session import now_ts
from service.repo._sql import id_in, id_slices, plain_rows, upsert_rows

# Persistence looks back at most this many days for the same hour of an earlier day.
PERSISTENCE_DAYS = 7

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
    max_days_back: int = PERSISTENCE_DAYS,
) -> ForecastWindow:
    """The forecast for [at, at + hours·1 h) with ``at`` floored to the hour.

    Each hour without a stored forecast falls back to persistence: the same hour of the
    previous day from hourly telemetry, or of the nearest earlier day (up to
    ``max_days_back``) when that hour is missing.
    """
    return forecast_windows(
        session, building_ids=[building_id], at_ts=at_ts, hours=hours,
        max_days_back=max_days_back,
    )[building_id]  # fmt: skip


@dataclass(frozen=True)
class PastWeather:
    """Covered hours' weather of B buildings on one hour grid (the source of persistence).

    ``t_out_c``, ``q_sol_wm2``: (B, P) from hour ``start_ts`` on; ``ok`` (B, P): the hour
    has a stored, covered row with both values.
    """

    start_ts: int
    t_out_c: NDArray[np.float64]
    q_sol_wm2: NDArray[np.float64]
    ok: NDArray[np.bool_]


def persistence_span(at_ts: int, hours: int, max_days_back: int) -> tuple[int, int]:
    """[start, end) of the hourly rows the persistence of a window reads."""
    start = int(at_ts) // HOUR_S * HOUR_S
    return start - max_days_back * DAY_S, start + hours * HOUR_S - DAY_S


def forecast_windows(
    session: Session,
    *,
    building_ids: Sequence[str],
    at_ts: int,
    hours: int = 24,
    max_days_back: int = PERSISTENCE_DAYS,
    past: PastWeather | None = None,
) -> dict[str, ForecastWindow]:
    """:func:`forecast_window` of many buildings: one statement for the stored forecasts
    and (unless the caller passes the buildings' ``past`` weather, rows in the order of
    ``building_ids``, covering :func:`persistence_span`) one for the hourly rows."""
    ids = list(dict.fromkeys(building_ids))
    index = {b: k for k, b in enumerate(ids)}
    start = int(at_ts) // HOUR_S * HOUR_S
    nb = len(ids)
    t_out = np.full((nb, hours), np.nan)
    q_sol = np.full((nb, hours), np.nan)
    stored = np.zeros((nb, hours), dtype=bool)
    for part in id_slices(ids):
        rows = plain_rows(
            session,
            select(_F.c.building_id, _F.c.hour_ts, _F.c.t_out_c, _F.c.q_sol_wm2).where(
                id_in(session, _F.c.building_id, part),
                _F.c.hour_ts >= start,
                _F.c.hour_ts < start + hours * HOUR_S,
            ),
        )
        for b, h, t, q in rows:
            k, i = index[b], (int(h) - start) // HOUR_S
            t_out[k, i], q_sol[k, i], stored[k, i] = t, q, True
    if past is None:
        past = past_weather(
            session, building_ids=ids, span=persistence_span(at_ts, hours, max_days_back)
        )
    source = np.where(stored, 1, 0)  # 0 missing, 1 forecast, 2 persistence
    grid = start + HOUR_S * np.arange(hours, dtype=np.int64)
    for days in range(1, max_days_back + 1):
        j = (grid - days * DAY_S - past.start_ts) // HOUR_S
        inside = (j >= 0) & (j < past.ok.shape[1])
        jj = np.where(inside, j, 0)
        found = inside[None, :] & past.ok[:, jj] & (source == 0)
        t_out = np.where(found, past.t_out_c[:, jj], t_out)
        q_sol = np.where(found, past.q_sol_wm2[:, jj], q_sol)
        source = np.where(found, 2, source)
    names = ("missing", "forecast", "persistence")
    return {
        b: ForecastWindow(
            hour_ts=grid.copy(),
            t_out_c=t_out[k],
            q_sol_wm2=q_sol[k],
            source=tuple(names[c] for c in source[k].tolist()),
        )
        for k, b in enumerate(ids)
    }


def past_weather(
    session: Session, *, building_ids: Sequence[str], span: tuple[int, int]
) -> PastWeather:
    """The covered hourly rows' weather of ``building_ids`` over ``span`` (hour starts)."""
    lo, hi = span
    n = max(0, (hi - lo) // HOUR_S)
    index = {b: k for k, b in enumerate(building_ids)}
    t_out = np.full((len(index), n), np.nan)
    q_sol = np.full((len(index), n), np.nan)
    for part in id_slices(list(index)):
        rows = plain_rows(
            session,
            select(_H.c.building_id, _H.c.hour_ts, _H.c.t_out_c, _H.c.q_sol_wm2).where(
                id_in(session, _H.c.building_id, part),
                _H.c.hour_ts >= lo,
                _H.c.hour_ts < hi,
                _H.c.missing.is_(False),
            ),
        )
        for b, h, t, q in rows:
            k, i = index[b], (int(h) - lo) // HOUR_S
            t_out[k, i] = np.nan if t is None else t
            q_sol[k, i] = np.nan if q is None else q
    return past_weather_of(lo, t_out, q_sol, np.zeros_like(t_out, dtype=bool))


def past_weather_of(
    start_ts: int,
    t_out_c: NDArray[np.float64],
    q_sol_wm2: NDArray[np.float64],
    missing: NDArray[np.bool_],
) -> PastWeather:
    """:class:`PastWeather` from dense hourly arrays (B, P) from ``start_ts``: an hour
    counts when it is not missing and both values are stored (not NaN)."""
    ok = ~missing & ~np.isnan(t_out_c) & ~np.isnan(q_sol_wm2)
    return PastWeather(start_ts=int(start_ts), t_out_c=t_out_c, q_sol_wm2=q_sol_wm2, ok=ok)
