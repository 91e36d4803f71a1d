"""Step 1 of the cycle: fold late samples into the hourly rows before learning.

Ingest refreshes the hours a request touches, but samples can reach the table by other
paths (bulk loads, a crash between insert and refresh, a clock that stamps receipts ahead
of the wall clock). Before each cycle every closed hour in the look-back whose raw samples
were received after its hourly row was computed, or that has samples but no hourly row,
is resampled again from all of its samples with :func:`controller.resample.resample_hourly`.
"""

from __future__ import annotations

from typing import cast

import numpy as np
from sqlalchemy import Table, func, select
from sqlalchemy.orm import Session

from controller.resample import CHANNELS, HOUR_S, resample_hourly
from service.db.models import Telemetry, TelemetryHourly
from service.repo._sql import upsert_rows
from service.repo.telemetry import get_samples, lock_building

_T = cast(Table, Telemetry.__table__)
_H = cast(Table, TelemetryHourly.__table__)


def stale_hours(
    session: Session, *, building_id: str, start_ts: int, end_ts: int
) -> dict[int, int]:
    """Hours in [start, end) whose samples are newer than their hourly row, or that have
    samples and no row: ``{hour_ts: newest received_ts of its samples}``."""
    hour = (_T.c.ts // HOUR_S) * HOUR_S
    raw = session.execute(
        select(hour, func.max(_T.c.received_ts))
        .where(_T.c.building_id == building_id, _T.c.ts >= start_ts, _T.c.ts < end_ts)
        .group_by(hour)
    ).all()
    computed = dict(
        session.execute(
            select(_H.c.hour_ts, _H.c.computed_ts).where(
                _H.c.building_id == building_id,
                _H.c.hour_ts >= start_ts,
                _H.c.hour_ts < end_ts,
            )
        ).all()
    )
    out: dict[int, int] = {}
    for h, received in raw:
        done = computed.get(int(h))
        if done is None or int(received) > int(done):
            out[int(h)] = int(received)
    return out


def refresh_stale_hours(
    session: Session,
    *,
    building_id: str,
    start_ts: int,
    end_ts: int,
    min_coverage: float,
    now_ts: int,
) -> list[int]:
    """Resample the stale hours of [start, end) (hour starts); returns them, oldest first.

    Each refreshed row is stamped with the later of ``now_ts`` and its newest receipt, so
    that it is not stale again until a newer sample arrives. The caller commits.
    """
    lock_building(session, building_id=building_id)  # no ingest between read and write
    stale = stale_hours(session, building_id=building_id, start_ts=start_ts, end_ts=end_ts)
    if not stale:
        return []
    hours = sorted(stale)
    rows: list[dict[str, object]] = []
    # Contiguous runs are read and resampled together: few queries, no gap-sized grids.
    for run in _runs(hours):
        lo, hi = run[0], run[-1] + HOUR_S
        samples = get_samples(session, building_id=building_id, start_ts=lo, end_ts=hi)
        arr = np.array([s[:6] for s in samples], dtype=np.float64).reshape(-1, 6)
        series = resample_hourly(
            arr[:, 0].astype(np.int64), arr[:, 1:6],
            defrost=np.array([s[6] for s in samples], dtype=bool),
            min_coverage=min_coverage, start_hour_s=lo, end_hour_s=hi,
        )  # fmt: skip
        values = series.values.tolist()
        for i, h in enumerate(series.hour_ts.tolist()):
            missing = bool(series.missing[i])
            row: dict[str, object] = {"building_id": building_id, "hour_ts": h}
            row.update({c: None if missing else values[i][j] for j, c in enumerate(CHANNELS)})
            row.update(
                coverage=float(series.coverage[i]), n_samples=int(series.n_samples[i]),
                missing=missing, defrost=bool(series.defrost[i]),
                computed_ts=max(int(now_ts), stale[h]),
            )  # fmt: skip
            rows.append(row)
    upsert_rows(session, _H, rows, keys=("building_id", "hour_ts"))
    session.flush()
    return hours


def _runs(hours: list[int]) -> list[list[int]]:
    runs: list[list[int]] = [[hours[0]]]
    for h in hours[1:]:
        if h == runs[-1][-1] + HOUR_S:
            runs[-1].append(h)
        else:
            runs.append([h])
    return runs
