"""Step 1 of the cycle: fold late samples into the hourly rows before learning.

Ingest refreshes the hours a request touches, but samples can reach the table by other
paths (bulk loads, a crash between insert and refresh, a clock that stamps receipts ahead
of the wall clock). Before each cycle every closed hour in the look-back whose raw samples
were received after its hourly row was computed, or that has samples but no hourly row,
is resampled again from all of its samples with :func:`controller.resample.resample_hourly`.

For a chunk of buildings every step is a fixed number of statements: two per-building
counts find the candidates (:func:`stale_candidates`), the candidates are locked and
their stale hours found exactly (:func:`stale_hours_many`), their samples read in one
statement, resampled in one vectorised call and upserted in one executemany.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import numpy as np
from sqlalchemy import Table, and_, func, or_, select
from sqlalchemy.orm import Session

from controller.resample import CHANNELS, resample_hourly
from controller.units import HOUR_S
from service.db.models import Telemetry, TelemetryHourly
from service.repo._sql import id_in, id_slices, plain_rows, upsert_rows
from service.repo.telemetry import lock_buildings

_T = cast(Table, Telemetry.__table__)
_H = cast(Table, TelemetryHourly.__table__)


def stale_hours(
    session: Session, *, building_id: str, start_ts: int, end_ts: int
) -> dict[int, int]:
    """Hours in [start, end) whose samples are newer than their hourly row, or that have
    samples and no row: ``{hour_ts: newest received_ts of its samples}``."""
    return stale_hours_many(
        session, building_ids=[building_id], start_ts=start_ts, end_ts=end_ts
    ).get(building_id, {})


def stale_hours_many(
    session: Session, *, building_ids: Sequence[str], start_ts: int, end_ts: int
) -> dict[str, dict[int, int]]:
    """:func:`stale_hours` of many buildings (only those with a stale hour appear): the
    newest receipt per (building, hour) of the samples, grouped in the database, against
    the hourly rows' ``computed_ts``; two statements per :data:`IN_MAX` ids."""
    hour = (_T.c.ts // HOUR_S) * HOUR_S
    out: dict[str, dict[int, int]] = {}
    for part in id_slices(list(dict.fromkeys(building_ids))):
        raw = session.execute(
            select(_T.c.building_id, hour, func.max(_T.c.received_ts))
            .where(id_in(session, _T.c.building_id, part), _T.c.ts >= start_ts, _T.c.ts < end_ts)
            .group_by(_T.c.building_id, hour)
        ).all()
        computed = {
            (b, int(h)): c
            for b, h, c in session.execute(
                select(_H.c.building_id, _H.c.hour_ts, _H.c.computed_ts).where(
                    id_in(session, _H.c.building_id, part),
                    _H.c.hour_ts >= start_ts,
                    _H.c.hour_ts < end_ts,
                )
            )
        }
        for b, h, received in raw:
            done = computed.get((b, int(h)))
            if done is None or int(received) > int(done):
                out.setdefault(b, {})[int(h)] = int(received)
    return out


def stale_candidates(
    session: Session, building_ids: Sequence[str], *, start_ts: int, end_ts: int
) -> set[str]:
    """The buildings of ``building_ids`` whose samples in [start, end) may differ from
    what their hourly rows were computed from: their sample count differs from the sum
    of their rows' ``n_samples``. Two cheap per-building counts, no per-hour grouping of
    the samples (the cost of :func:`stale_hours_many`, which then tests the candidates
    exactly).

    Why this finds every hour whose row is out of date: samples are only ever added
    (never updated or deleted, but with their building), and a row counts its hour's
    samples when it is computed; so an hour that gained samples since, or that has
    samples and no row, makes the building's two counts differ. An hour whose samples
    are unchanged but one of whose receipts is stamped after its row was computed (a
    clock ahead of the computing one) is not a candidate: resampling it would give the
    same row.
    """
    out: set[str] = set()
    for part in id_slices(list(dict.fromkeys(building_ids))):
        counted: dict[str, int] = dict(
            session.execute(
                select(_T.c.building_id, func.count())
                .where(
                    id_in(session, _T.c.building_id, part), _T.c.ts >= start_ts, _T.c.ts < end_ts
                )
                .group_by(_T.c.building_id)
            ).all()
        )
        rows: dict[str, int | None] = dict(
            session.execute(
                select(_H.c.building_id, func.sum(_H.c.n_samples))
                .where(
                    id_in(session, _H.c.building_id, part),
                    _H.c.hour_ts >= start_ts,
                    _H.c.hour_ts < end_ts,
                )
                .group_by(_H.c.building_id)
            ).all()
        )
        out.update(b for b, n in counted.items() if int(n) != int(rows.get(b) or 0))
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
    return refresh_stale_many(
        session, building_ids=[building_id], start_ts=start_ts, end_ts=end_ts,
        min_coverage=min_coverage, now_ts=now_ts,
    ).get(building_id, [])  # fmt: skip


def refresh_stale_many(
    session: Session,
    *,
    building_ids: Sequence[str],
    start_ts: int,
    end_ts: int,
    min_coverage: float,
    now_ts: int,
) -> dict[str, list[int]]:
    """:func:`refresh_stale_hours` of many buildings: the refreshed hours of each building
    that had any. The buildings are locked first (no ingest between read and write)."""
    ids = sorted(set(building_ids))
    if not ids:
        return {}
    lock_buildings(session, building_ids=ids)
    stale = stale_hours_many(session, building_ids=ids, start_ts=start_ts, end_ts=end_ts)
    if not stale:
        return {}
    order = sorted(stale)
    # Samples of the stale hours' span of each building, in one statement.
    spans = {b: (min(stale[b]), max(stale[b]) + HOUR_S) for b in order}
    cols = [_T.c.building_id, _T.c.ts, *(_T.c[c] for c in CHANNELS), _T.c.defrost]
    samples: list[tuple[object, ...]] = []
    for part in id_slices(order):
        cond = or_(
            *(
                and_(_T.c.building_id == b, _T.c.ts >= spans[b][0], _T.c.ts < spans[b][1])
                for b in part
            )
        )
        samples.extend(plain_rows(session, select(*cols).where(cond)))
    rows = _resampled_rows(order, stale, spans, samples, min_coverage, now_ts)
    upsert_rows(session, _H, rows, keys=("building_id", "hour_ts"))
    session.flush()
    return {b: sorted(stale[b]) for b in order}


def _resampled_rows(
    order: list[str],
    stale: dict[str, dict[int, int]],
    spans: dict[str, tuple[int, int]],
    samples: list[tuple[object, ...]],
    min_coverage: float,
    now_ts: int,
) -> list[dict[str, object]]:
    """The hourly rows of the stale hours, from one :func:`resample_hourly` call.

    Each building's span is moved onto its own stretch of one shared time axis (by a
    whole number of hours, so 5-minute slots and hour boundaries are kept): an hour's
    values depend only on its own samples, so this equals resampling each building
    alone."""
    offset: dict[str, int] = {}
    total = 0
    for b in order:
        lo, hi = spans[b]
        offset[b] = total - lo
        total += hi - lo
    if samples:
        c = list(zip(*samples, strict=True))
        shift = np.fromiter((offset[str(b)] for b in c[0]), dtype=np.int64, count=len(samples))
        ts = np.asarray(c[1], dtype=np.int64) + shift
        values = np.array(c[2:7], dtype=np.float64).T
        defrost = np.asarray(c[7], dtype=bool)
    else:
        ts, values, defrost = np.zeros(0, np.int64), np.zeros((0, 5)), np.zeros(0, bool)
    series = resample_hourly(
        ts, values, defrost=defrost, min_coverage=min_coverage, start_hour_s=0, end_hour_s=total
    )
    vals = series.values.tolist()
    rows: list[dict[str, object]] = []
    for b in order:
        for h in sorted(stale[b]):
            i = (h + offset[b]) // HOUR_S
            missing = bool(series.missing[i])
            row: dict[str, object] = {"building_id": b, "hour_ts": h}
            row.update({ch: None if missing else vals[i][j] for j, ch in enumerate(CHANNELS)})
            row.update(
                coverage=float(series.coverage[i]), n_samples=int(series.n_samples[i]),
                missing=missing, defrost=bool(series.defrost[i]),
                computed_ts=max(int(now_ts), stale[b][h]),
            )  # fmt: skip
            rows.append(row)
    return rows
