"""Raw 5-minute telemetry and its hourly resampling, in bulk.

A sample is the tuple ``(ts, t_in_c, t_out_c, q_sol_wm2, p_hp_kw, p_bh_kw, defrost)`` with
``ts`` in UTC epoch seconds: plain tuples, because per-row ORM objects are far too slow for
a year of samples in one request.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np
from sqlalchemy import Table, func, select, update
from sqlalchemy.orm import Session

from controller.resample import CHANNELS, DEFAULT_MIN_COVERAGE, HourlySeries
from controller.resample import resample_hourly as _resample
from controller.units import HOUR_S
from service.db.models import Building, Telemetry, TelemetryHourly
from service.db.session import now_ts
from service.repo._sql import id_in, id_slices, plain_rows, upsert_rows

Sample = tuple[int, float, float, float, float, float, bool]
SAMPLE_COLUMNS: tuple[str, ...] = ("ts", *CHANNELS, "defrost")
_T = cast(Table, Telemetry.__table__)
_H = cast(Table, TelemetryHourly.__table__)


@dataclass
class AddResult:
    """Indices (into the ``samples`` given) of each outcome of :func:`add_samples`."""

    accepted: list[int] = field(default_factory=list)
    duplicates: list[int] = field(default_factory=list)
    conflicts: list[int] = field(default_factory=list)


def _select_samples(
    session: Session, building_id: str, start_ts: int, end_ts: int, limit: int | None = None
) -> list[Sample]:
    cols = [_T.c[name] for name in SAMPLE_COLUMNS]
    stmt = (
        select(*cols)
        .where(_T.c.building_id == building_id, _T.c.ts >= start_ts, _T.c.ts < end_ts)
        .order_by(_T.c.ts)
    )
    if limit is not None:
        stmt = stmt.limit(limit)
    return [(int(r[0]), r[1], r[2], r[3], r[4], r[5], bool(r[6])) for r in session.execute(stmt)]


def lock_building(session: Session, *, building_id: str) -> None:
    """Make this transaction the only writer of the building's telemetry until it ends
    (:func:`lock_buildings` of one)."""
    lock_buildings(session, building_ids=[building_id])


def lock_buildings(session: Session, *, building_ids: Sequence[str]) -> None:
    """Make this transaction the only writer of these buildings' telemetry until it ends.

    The hourly rows are computed from the samples a transaction reads; a concurrent
    writer's samples, committed after that read, would be missing from them for good.
    PostgreSQL: a row lock on each building row (``FOR NO KEY UPDATE``, the lock an
    update takes), taken in id order so that two multi-building lockers never deadlock;
    the transaction's later statements then see the previous holder's rows. SQLite: a
    no-op update of the rows, which takes the database write lock before the read, not
    after it.
    """
    ids = sorted(set(building_ids))
    if not ids:
        return
    for part in id_slices(ids):
        if session.get_bind().dialect.name == "postgresql":
            session.execute(
                select(Building.id)
                .where(id_in(session, Building.id, part))
                .order_by(Building.id)
                .with_for_update(key_share=True)
            ).all()
        else:
            session.execute(
                update(Building)
                .where(id_in(session, Building.id, part))
                .values(updated_ts=Building.updated_ts)
                .execution_options(synchronize_session=False)
            )


def add_samples(
    session: Session,
    *,
    building_id: str,
    samples: Sequence[Sample],
    received_ts: int | None = None,
    min_coverage: float = DEFAULT_MIN_COVERAGE,
) -> AddResult:
    """Store new samples, classify resends, and refresh the hourly rows they touch.

    A sample whose timestamp is already stored (or earlier in ``samples``) with identical
    values is a duplicate; with different values it is a conflict and is not stored.
    Validation of the values is the caller's job (:mod:`service.ingest`).
    """
    result = AddResult()
    if not samples:
        return result
    lock_building(session, building_id=building_id)
    received = now_ts() if received_ts is None else received_ts
    lo = min(s[0] for s in samples) // HOUR_S * HOUR_S
    hi = max(s[0] for s in samples) // HOUR_S * HOUR_S + HOUR_S
    # One bulk select over the touched hours: it classifies resends and, together with the
    # new rows, holds everything the hourly refresh needs.
    existing = {s[0]: s for s in _select_samples(session, building_id, lo, hi)}
    seen: dict[int, Sample] = {}
    for i, sample in enumerate(samples):
        ts = sample[0]
        prior = existing.get(ts) or seen.get(ts)
        if prior is not None:
            (result.duplicates if prior == sample else result.conflicts).append(i)
            continue
        seen[ts] = sample
        result.accepted.append(i)
    if seen:
        _insert_new(session, building_id, list(seen.values()), received)
        touched = {s[0] // HOUR_S * HOUR_S for s in seen.values()}
        _refresh_hourly(
            session, building_id, [*existing.values(), *seen.values()], touched, min_coverage
        )
    session.flush()
    return result


def _insert_new(session: Session, building_id: str, rows: list[Sample], received: int) -> None:
    # Straight to the driver's executemany: building SQLAlchemy parameters row by row costs
    # more than SQLite's insert itself for a year of samples. ON CONFLICT DO NOTHING guards
    # against a concurrent writer that stored the same ts since the classifying select.
    conn = session.connection()
    mark = "?" if conn.dialect.paramstyle == "qmark" else "%s"
    columns = ("building_id", *SAMPLE_COLUMNS, "received_ts")
    sql = (
        f"INSERT INTO telemetry ({', '.join(columns)}) VALUES ({', '.join([mark] * len(columns))})"
        " ON CONFLICT (building_id, ts) DO NOTHING"
    )
    conn.exec_driver_sql(sql, [(building_id, *r, received) for r in rows])


def _refresh_hourly(
    session: Session,
    building_id: str,
    rows: Sequence[Sample],
    touched: set[int],
    min_coverage: float,
) -> None:
    arr = np.array([r[:6] for r in rows], dtype=np.float64)
    hourly = _resample(
        arr[:, 0].astype(np.int64),
        arr[:, 1:6],
        defrost=np.array([r[6] for r in rows], dtype=bool),
        min_coverage=min_coverage,
    )
    computed = now_ts()
    out: list[dict[str, object]] = []
    values = hourly.values.tolist()
    for i, hour in enumerate(hourly.hour_ts.tolist()):
        if hour not in touched:
            continue
        row: dict[str, object] = {"building_id": building_id, "hour_ts": hour}
        missing = bool(hourly.missing[i])
        for j, name in enumerate(CHANNELS):
            row[name] = None if missing else values[i][j]
        row.update(
            coverage=float(hourly.coverage[i]),
            n_samples=int(hourly.n_samples[i]),
            missing=missing,
            defrost=bool(hourly.defrost[i]),
            computed_ts=computed,
        )
        out.append(row)
    upsert_rows(session, _H, out, keys=("building_id", "hour_ts"))


def get_samples(
    session: Session, *, building_id: str, start_ts: int, end_ts: int, limit: int | None = None
) -> list[Sample]:
    """Stored samples with ``start_ts <= ts < end_ts``, oldest first, at most ``limit``."""
    return _select_samples(session, building_id, start_ts, end_ts, limit)


def get_samples_many(
    session: Session, *, building_ids: Sequence[str], start_ts: int, end_ts: int
) -> dict[str, list[Sample]]:
    """:func:`get_samples` of many buildings in one statement per :data:`IN_MAX` ids:
    every id of ``building_ids`` maps to its samples (possibly none), oldest first."""
    out: dict[str, list[Sample]] = {b: [] for b in building_ids}
    cols = [_T.c.building_id, *(_T.c[name] for name in SAMPLE_COLUMNS)]
    for part in id_slices(list(out)):
        stmt = (
            select(*cols)
            .where(id_in(session, _T.c.building_id, part), _T.c.ts >= start_ts, _T.c.ts < end_ts)
            .order_by(_T.c.building_id, _T.c.ts)
        )
        for r in plain_rows(session, stmt):
            out[r[0]].append((int(r[1]), r[2], r[3], r[4], r[5], r[6], bool(r[7])))
    return out


def newest_sample_ts_many(
    session: Session, *, building_ids: Sequence[str], before_ts: int
) -> dict[str, int | None]:
    """The newest sample time before ``before_ts`` of each building (None: no sample);
    one index look-up per building, in one statement."""
    out: dict[str, int | None] = dict.fromkeys(building_ids)
    newest = (
        select(func.max(_T.c.ts))
        .where(_T.c.building_id == Building.id, _T.c.ts < before_ts)
        .scalar_subquery()
    )
    for part in id_slices(list(out)):
        for b, ts in session.execute(
            select(Building.id, newest).where(id_in(session, Building.id, part))
        ):
            out[b] = None if ts is None else int(ts)
    return out


def sample_span(session: Session, *, building_id: str) -> tuple[int, int] | None:
    """(first ts, last ts) of the building's samples, None when it has none."""
    lo, hi = session.execute(
        select(func.min(_T.c.ts), func.max(_T.c.ts)).where(_T.c.building_id == building_id)
    ).one()
    return None if lo is None else (int(lo), int(hi))


def get_hourly(session: Session, *, building_id: str, start_ts: int, end_ts: int) -> HourlySeries:
    """Hourly rows for the hours in [start_ts, end_ts) on a dense grid.

    Hours with no stored row have no samples: coverage 0, missing, NaN values.
    """
    return get_hourly_many(session, building_ids=[building_id], start_ts=start_ts, end_ts=end_ts)[
        building_id
    ]


def get_hourly_many(
    session: Session, *, building_ids: Sequence[str], start_ts: int, end_ts: int
) -> dict[str, HourlySeries]:
    """:func:`get_hourly` of many buildings, one statement per :data:`IN_MAX` ids.

    The rows are scattered into (B, H) arrays with numpy; each building's series is a
    view of its row of those arrays, all on the same hour grid.
    """
    start = start_ts // HOUR_S * HOUR_S
    end = -(-end_ts // HOUR_S) * HOUR_S
    n = max(0, (end - start) // HOUR_S)
    ids = list(dict.fromkeys(building_ids))
    index = {b: k for k, b in enumerate(ids)}
    nb = len(ids)
    values = np.full((nb, n, len(CHANNELS)), np.nan)
    coverage = np.zeros((nb, n))
    n_samples = np.zeros((nb, n), dtype=np.int64)
    missing = np.ones((nb, n), dtype=bool)
    defrost = np.zeros((nb, n), dtype=bool)
    cols = [_H.c.building_id, _H.c.hour_ts, *(_H.c[c] for c in CHANNELS), _H.c.coverage]
    for part in id_slices(ids):
        stmt = select(*cols, _H.c.n_samples, _H.c.missing, _H.c.defrost).where(
            id_in(session, _H.c.building_id, part), _H.c.hour_ts >= start, _H.c.hour_ts < end
        )
        rows = plain_rows(session, stmt)
        if not rows:
            continue
        c = list(zip(*rows, strict=True))
        b = np.fromiter((index[x] for x in c[0]), dtype=np.int64, count=len(rows))
        h = (np.asarray(c[1], dtype=np.int64) - start) // HOUR_S
        # None (a missing hour's NULL) becomes NaN in a float array.
        values[b, h] = np.array(c[2:7], dtype=np.float64).T
        coverage[b, h] = np.asarray(c[7], dtype=np.float64)
        n_samples[b, h] = np.asarray(c[8], dtype=np.int64)
        missing[b, h] = np.asarray(c[9], dtype=bool)
        defrost[b, h] = np.asarray(c[10], dtype=bool)
    grid = start + HOUR_S * np.arange(n, dtype=np.int64)
    return {
        bid: HourlySeries(
            hour_ts=grid,
            values=values[k],
            coverage=coverage[k],
            n_samples=n_samples[k],
            missing=missing[k],
            defrost=defrost[k],
        )
        for k, bid in enumerate(ids)
    }
