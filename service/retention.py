"""Data retention: the daily purge that keeps the database bounded.

Each kind of data is kept for its ``BLDGCTL_RETENTION_*_DAYS`` (0: for ever); a row is
deleted when its time (``ts``, ``hour_ts``, ``at_ts``) lies before the *cut-off*, the
start of the hour ``days`` × 24 h before now. :class:`~service.core.settings.Settings` refuses
a retention shorter than what the cycle still reads (its history window, its catch-up
window), so a purge never changes a plan.

=================  =============================================  ====================
kind               tables                                         setting
=================  =============================================  ====================
5-minute samples   ``telemetry``                                  ``telemetry_days``
hourly rows        ``telemetry_hourly``, ``forecasts``,           ``hourly_days``
                   ``energy_prices``
plans              ``plans``                                      ``plans_days``
cycle runs         ``cycle_runs``                                 ``cycle_runs_days``
audit              ``audit_log``                                  ``audit_days``
=================  =============================================  ====================

Parameter versions are *compacted* (:func:`versions_to_keep`) rather than cut off, and
the dashboard's parameter history, the first-fit check and the version in use all
survive it.

Deletes run per building in chunks of :data:`CHUNK_ROWS` rows, one short transaction
each, so that ingest (SQLite has one writer) waits at most one chunk. On SQLite the freed
pages go back to the file system with ``PRAGMA incremental_vacuum``; PostgreSQL's
autovacuum makes them reusable in place. :class:`PurgeTask` is what the scheduler runs
once a day (on PostgreSQL under an advisory lock: one replica purges at a time); running
it twice deletes nothing the second time.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import Column, Engine, Table, delete, func, select, text

from controller.units import HOUR_S
from service.core.settings import Settings
from service.cycle.scheduling.leader import lock_namespace
from service.db.engine import sqlite_path
from service.db.models import (
    AuditLog,
    Building,
    CycleRun,
    EnergyPrice,
    Forecast,
    ParamVersion,
    Plan,
    Telemetry,
    TelemetryHourly,
)

log = logging.getLogger("bldgctl.retention")

DAY_S = 24 * HOUR_S
#: Rows deleted per transaction (and per building) at most.
CHUNK_ROWS = 20_000
#: Reasons of parameter versions that are always kept: a first fit, or a recalibration
#: after a change of the building's weights or calibration mode.
CALIBRATION_REASONS = ("initial-fit", "recalibration")  # service.cycle.storage.inputs.INITIAL_FIT


@dataclass(frozen=True)
class Kind:
    """One kind of time-stamped data: its tables (and time column) and its setting."""

    name: str
    setting: str
    tables: tuple[tuple[Table, str], ...]


def _t(model: Any) -> Table:
    table = model.__table__
    assert isinstance(table, Table)
    return table


KINDS = (
    Kind("telemetry", "telemetry_days", ((_t(Telemetry), "ts"),)),
    Kind(
        "hourly",
        "hourly_days",
        (
            (_t(TelemetryHourly), "hour_ts"),
            (_t(Forecast), "hour_ts"),
            (_t(EnergyPrice), "hour_ts"),
        ),
    ),
    Kind("plans", "plans_days", ((_t(Plan), "hour_ts"),)),
    Kind("cycle_runs", "cycle_runs_days", ((_t(CycleRun), "hour_ts"),)),
    Kind("audit", "audit_days", ((_t(AuditLog), "at_ts"),)),
)


def cutoff_ts(now_ts: int, days: int) -> int | None:
    """The first kept time for ``days`` of retention: the start of the hour ``days`` days
    before ``now_ts`` (None: ``days`` is 0, keep everything)."""
    if days <= 0:
        return None
    return (now_ts - days * DAY_S) // HOUR_S * HOUR_S


@dataclass
class PurgeReport:
    """What a purge deleted (or, dry, would delete): rows per table, and on SQLite the
    bytes the file shrank by."""

    now_ts: int
    dry_run: bool
    cutoffs: dict[str, int | None] = field(default_factory=dict)
    deleted: dict[str, int] = field(default_factory=dict)
    size_before_bytes: int | None = None
    size_after_bytes: int | None = None
    seconds: float = 0.0
    skipped: str | None = None  # why nothing ran (another replica purges)

    @property
    def total(self) -> int:
        return sum(self.deleted.values())

    def lines(self) -> list[str]:
        """One line per table, then the space reclaimed (what ``bldgctl db purge`` prints)."""
        from service.core.timeutil import iso

        if self.skipped:
            return [f"purge skipped: {self.skipped}"]
        verb = "would delete" if self.dry_run else "deleted"
        out = []
        for table, n in self.deleted.items():
            cut = self.cutoffs.get(table)
            before = "compacted" if cut is None else f"before {iso(cut)}"
            out.append(f"{table}: {verb} {n} row(s) ({before})")
        kept = [k.name for k in KINDS if all(self.cutoffs.get(t.name) is None for t, _ in k.tables)]
        if kept:
            out.append(f"kept for ever (retention 0): {', '.join(kept)}")
        if self.dry_run and self.size_before_bytes is not None:
            out.append(f"database file: {self.size_before_bytes} bytes")
        elif self.size_before_bytes is not None and self.size_after_bytes is not None:
            out.append(f"database file: {self.size_before_bytes} → {self.size_after_bytes} bytes")
        out.append(f"total: {verb} {self.total} row(s) in {self.seconds:.2f} s")
        return out


def _delete_older(
    engine: Engine, table: Table, column: str, cutoff: int, ids: Sequence[str], dry_run: bool
) -> int:
    """Delete (or count) the rows of ``table`` with ``column`` < ``cutoff``, per building in
    chunks of :data:`CHUNK_ROWS` (the primary key (building_id, time) finds them)."""
    col: Column[Any] = table.c[column]
    bcol: Column[Any] = table.c["building_id"]
    total = 0
    for b in ids:
        if dry_run:
            with engine.connect() as conn:
                stmt = select(func.count()).select_from(table).where(bcol == b, col < cutoff)
                total += int(conn.execute(stmt).scalar_one())
            continue
        while True:
            # The chunk's bound is read first, the delete then opens the write transaction
            # (on SQLite a read transaction that later writes can fail at once, not wait).
            with engine.connect() as conn:
                bound = conn.execute(
                    select(col)
                    .where(bcol == b, col < cutoff)
                    .order_by(col)
                    .offset(CHUNK_ROWS)
                    .limit(1)
                ).scalar()
            upper = cutoff if bound is None else int(bound)
            with engine.begin() as conn:
                total += int(conn.execute(delete(table).where(bcol == b, col < upper)).rowcount)
            if bound is None:
                break
    return total


@dataclass(frozen=True)
class VersionInfo:
    """What compaction needs to know of one parameter version."""

    id: int
    version: int
    created_ts: int
    reason: str
    structure: tuple[tuple[str, ...], tuple[str, ...] | None]
    learned_until_ts: int | None


def versions_to_keep(versions: Iterable[VersionInfo], *, now_ts: int, all_days: int) -> set[int]:
    """The ids of one building's parameter versions that compaction keeps.

    Kept: every version created in the newest ``all_days`` days; of older ones the last
    of each UTC day; and always the first version, the newest, the one learned from the
    newest data (the cycle's version in use), every first fit or recalibration
    (:data:`CALIBRATION_REASONS`: published after a change of weights or mode) and every
    version whose structure (the names of θ_state and θ_cost) differs from the version
    before it. A deleted version has the structure of the version before it, so
    compacting again keeps the same set.
    """
    rows = sorted(versions, key=lambda v: v.version)
    if not rows:
        return set()
    recent = now_ts - all_days * DAY_S
    keep = {rows[0].id, rows[-1].id}
    learned = [v for v in rows if v.learned_until_ts is not None]
    if learned:
        keep.add(max(learned, key=lambda v: (v.learned_until_ts or 0, v.version)).id)
    last_of_day: dict[int, VersionInfo] = {}
    for prev, v in zip([None, *rows[:-1]], rows, strict=True):
        if v.created_ts >= recent:
            keep.add(v.id)
        else:
            last_of_day[v.created_ts // DAY_S] = v  # rows are in version order
        if any(r in v.reason.split("+") for r in CALIBRATION_REASONS):
            keep.add(v.id)
        if prev is not None and prev.structure != v.structure:
            keep.add(v.id)
    keep.update(v.id for v in last_of_day.values())
    return keep


def _version_infos(engine: Engine, building_id: str) -> list[VersionInfo]:
    pv = ParamVersion
    stmt = select(
        pv.id, pv.version, pv.created_ts, pv.reason, pv.theta_state, pv.theta_cost,
        pv.learned_until_ts,
    ).where(pv.building_id == building_id)  # fmt: skip
    with engine.connect() as conn:
        return [
            VersionInfo(
                id=int(r.id),
                version=int(r.version),
                created_ts=int(r.created_ts),
                reason=str(r.reason),
                structure=(
                    tuple(sorted(r.theta_state or {})),
                    None if r.theta_cost is None else tuple(sorted(r.theta_cost)),
                ),
                learned_until_ts=None if r.learned_until_ts is None else int(r.learned_until_ts),
            )
            for r in conn.execute(stmt)
        ]


def _compact_versions(
    engine: Engine, ids: Sequence[str], *, now_ts: int, all_days: int, dry_run: bool
) -> int:
    total = 0
    for b in ids:
        infos = _version_infos(engine, b)
        keep = versions_to_keep(infos, now_ts=now_ts, all_days=all_days)
        drop = sorted(v.id for v in infos if v.id not in keep)
        total += len(drop)
        if dry_run:
            continue
        for start in range(0, len(drop), 1000):
            with engine.begin() as conn:
                conn.execute(
                    delete(ParamVersion).where(ParamVersion.id.in_(drop[start : start + 1000]))
                )
    return total


def database_bytes(engine: Engine) -> int | None:
    """Size of a SQLite database on disk (file + WAL), None for other databases."""
    path = sqlite_path(engine.url.render_as_string(hide_password=False))
    if path is None:
        return None
    wal = Path(f"{path}-wal")
    return sum(p.stat().st_size for p in (path, wal) if p.exists())


def ensure_incremental_vacuum(engine: Engine) -> bool:
    """Switch an older SQLite file to ``auto_vacuum=INCREMENTAL`` (one ``VACUUM``, which
    rewrites the file and holds the write lock meanwhile: run it while nothing else
    writes). Returns whether it converted; new files are created incremental already."""
    if engine.dialect.name != "sqlite":
        return False
    with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
        if int(conn.exec_driver_sql("PRAGMA auto_vacuum").scalar_one()) == 2:
            return False
        conn.exec_driver_sql("PRAGMA auto_vacuum=INCREMENTAL")
        conn.exec_driver_sql("VACUUM")
        converted = int(conn.exec_driver_sql("PRAGMA auto_vacuum").scalar_one()) == 2
    if converted:
        log.info("database switched to incremental auto-vacuum (one-time VACUUM)")
    return converted


def reclaim_space(engine: Engine) -> None:
    """Give the pages freed by a purge back to the file system (SQLite): an incremental
    vacuum, then a checkpoint that truncates the WAL. A no-op on PostgreSQL."""
    if engine.dialect.name != "sqlite":
        return
    with engine.connect().execution_options(isolation_level="AUTOCOMMIT") as conn:
        # SQLite frees one page per step of this pragma and an execute() steps once:
        # executescript() runs it to the end, on the driver's connection.
        conn.connection.dbapi_connection.executescript(  # type: ignore[union-attr]
            "PRAGMA incremental_vacuum;"
        )
        conn.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)").fetchall()


@contextmanager
def purge_lock(engine: Engine) -> Iterator[bool]:
    """Yields whether this process may purge: always on SQLite (one scheduler per file);
    on PostgreSQL while it holds a transaction-level advisory lock of its own (a first
    key next to the hourly cycle's, so the two never collide)."""
    if engine.dialect.name != "postgresql":
        yield True
        return
    with engine.connect() as conn, conn.begin():
        schema = str(conn.execute(text("SELECT current_schema()")).scalar_one())
        ns = (lock_namespace(schema) + 1) & 0x7FFFFFFF
        got = conn.execute(text("SELECT pg_try_advisory_xact_lock(:ns, 0)"), {"ns": ns})
        yield bool(got.scalar_one())


def purge(engine: Engine, settings: Settings, *, now_ts: int, dry_run: bool = False) -> PurgeReport:
    """Delete what the retention settings no longer keep (module docstring); with
    ``dry_run`` only count it. Reclaims the space on SQLite."""
    started = time.perf_counter()
    report = PurgeReport(now_ts=now_ts, dry_run=dry_run)
    with purge_lock(engine) as leading:
        if not leading:
            report.skipped = "another process is purging this database"
            return report
        report.size_before_bytes = database_bytes(engine)
        with engine.connect() as conn:
            ids = [
                str(b) for b in conn.execute(select(Building.id).order_by(Building.id)).scalars()
            ]
        for kind in KINDS:
            cut = cutoff_ts(now_ts, int(getattr(settings.retention, kind.setting)))
            for table, column in kind.tables:
                report.cutoffs[table.name] = cut
                if cut is None:
                    continue
                if table.name == "audit_log":  # few rows, no per-building time key
                    report.deleted[table.name] = _delete_audit(engine, cut, dry_run)
                else:
                    report.deleted[table.name] = _delete_older(
                        engine, table, column, cut, ids, dry_run
                    )
        report.cutoffs["param_versions"] = None
        report.deleted["param_versions"] = _compact_versions(
            engine, ids, now_ts=now_ts, all_days=settings.retention.params_all_days,
            dry_run=dry_run,
        )  # fmt: skip
        if not dry_run:
            reclaim_space(engine)
        report.size_after_bytes = database_bytes(engine)
    report.seconds = time.perf_counter() - started
    return report


def _delete_audit(engine: Engine, cutoff: int, dry_run: bool) -> int:
    old = AuditLog.at_ts < cutoff
    with engine.begin() as conn:
        if dry_run:
            return int(conn.execute(select(func.count()).where(old)).scalar_one())
        return int(conn.execute(delete(AuditLog).where(old)).rowcount)


class PurgeTask:
    """The scheduler's daily purge: :meth:`run` purges now; :meth:`run_if_due` purges at
    most once per UTC day of ``now_ts`` (idempotent: a second purge finds nothing)."""

    def __init__(self, engine: Engine, settings: Settings) -> None:
        self.engine, self.settings = engine, settings
        self.last_day: int | None = None
        self.last_report: PurgeReport | None = None

    def run(self, now_ts: int) -> PurgeReport:
        report = purge(self.engine, self.settings, now_ts=now_ts)
        self.last_report = report
        if report.skipped is None:
            self.last_day = now_ts // DAY_S
            log.info("purge: %s", "; ".join(report.lines()))
        return report

    def run_if_due(self, now_ts: int) -> PurgeReport | None:
        if not self.settings.retention.purge_enabled or self.last_day == now_ts // DAY_S:
            return None
        try:
            return self.run(now_ts)
        except Exception:  # the next hour's run tries again; the cycle is not affected
            log.exception("purge failed; retried at the next scheduled run")
            return None


__all__ = [
    "KINDS",
    "PurgeReport",
    "PurgeTask",
    "VersionInfo",
    "cutoff_ts",
    "database_bytes",
    "ensure_incremental_vacuum",
    "purge",
    "reclaim_space",
    "versions_to_keep",
]
