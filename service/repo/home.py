"""A home's own settings: temporary holds, away periods, hourly prices, equipment limits.

Holds and away periods are only ever ended or cancelled, never deleted, so the audit log
and the plans that used them stay explainable. Every homeowner-facing change is audited.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Table, select
from sqlalchemy.orm import Session

from controller.agent.comfort_floor import DEFAULT_MIN_INDOOR_C
from controller.units import HOUR_S
from service.db.models import AwayPeriod, Building, EnergyPrice, Hold
from service.repo._sql import id_in, id_slices, upsert_rows
from service.repo.audit import add_audit


def min_indoor_of(building: Building) -> float:
    """The building's comfort floor, °C (the default before its row is first written)."""
    value = building.min_indoor_c
    return DEFAULT_MIN_INDOOR_C if value is None else float(value)


#: Building columns of the home settings (PATCH /v1/buildings/{id}).
SETTING_COLUMNS = (
    "power_cap_kw",
    "bh_lockout_above_c",
    "hp_lockout_below_c",
    "hp_min_kw",
    "comfort_band_c",
    "min_indoor_c",
)


@dataclass(frozen=True)
class Overrides:
    """Holds and away periods touching a window, for the targets of a plan."""

    holds: tuple[tuple[int, int, float], ...]  # (start_ts, end_ts, setpoint_c), ended applied
    away: tuple[tuple[int, int, float], ...]

    def target_at(self, ts: int, schedule_c: float) -> tuple[float, str]:
        """The target at ``ts`` and where it comes from: hold, away or schedule."""
        for start, end, value in self.holds:
            if start <= ts < end:
                return value, "hold"
        for start, end, value in self.away:
            if start <= ts < end:
                return value, "away"
        return schedule_c, "schedule"

    def targets(
        self, ts: NDArray[np.int64], schedule_c: NDArray[np.float64]
    ) -> tuple[NDArray[np.float64], tuple[str, ...]]:
        """:meth:`target_at` of every time in ``ts`` (N,) with its schedule (N,), vectorised:
        the periods are applied last-to-first, so the first in order wins, as there."""
        targets = np.array(schedule_c, dtype=np.float64, copy=True)
        if not self.holds and not self.away:
            return targets, ("schedule",) * len(targets)
        source = np.full(len(targets), "schedule", dtype=object)
        for kind, periods in (("away", self.away), ("hold", self.holds)):
            for start, end, value in reversed(periods):
                inside = (ts >= start) & (ts < end)
                targets[inside] = value
                source[inside] = kind
        return targets, tuple(source.tolist())


def active_hold(session: Session, *, building_id: str, at_ts: int) -> Hold | None:
    """The hold in force at ``at_ts`` (the newest if several), or None."""
    rows = session.scalars(
        select(Hold)
        .where(Hold.building_id == building_id, Hold.start_ts <= at_ts, Hold.end_ts > at_ts)
        .order_by(Hold.id.desc())
    )
    for row in rows:
        if row.ended_ts is None or row.ended_ts > at_ts:
            return row
    return None


def start_hold(
    session: Session, *, building_id: str, setpoint_c: float, start_ts: int, end_ts: int, actor: str
) -> Hold:
    """A new hold from ``start_ts``; one already in force ends then. Audited."""
    old = active_hold(session, building_id=building_id, at_ts=start_ts)
    if old is not None:
        old.ended_ts = start_ts
    row = Hold(
        building_id=building_id, setpoint_c=float(setpoint_c), start_ts=int(start_ts),
        end_ts=int(end_ts), ended_ts=None, created_by=actor,
    )  # fmt: skip
    session.add(row)
    add_audit(
        session, building_id=building_id, actor=actor, setting="hold",
        old=None if old is None else hold_json(old),
        new={"setpoint_c": float(setpoint_c), "start_ts": start_ts, "end_ts": end_ts},
        at_ts=start_ts,
    )  # fmt: skip
    session.flush()
    return row


def end_hold(session: Session, *, building_id: str, at_ts: int, actor: str) -> Hold | None:
    """End the hold in force (None when there is none). Audited."""
    row = active_hold(session, building_id=building_id, at_ts=at_ts)
    if row is None:
        return None
    row.ended_ts = int(at_ts)
    add_audit(
        session, building_id=building_id, actor=actor, setting="hold", old=hold_json(row),
        new=None, at_ts=at_ts,
    )  # fmt: skip
    session.flush()
    return row


def hold_json(row: Hold) -> dict[str, Any]:
    return {"id": row.id, "setpoint_c": row.setpoint_c, "start_ts": row.start_ts,
            "end_ts": row.end_ts}  # fmt: skip


def add_away(
    session: Session,
    *,
    building_id: str,
    setpoint_c: float,
    start_ts: int,
    end_ts: int,
    actor: str,
    now_ts: int,
) -> AwayPeriod:
    """A new away period (validated by the caller). Audited."""
    row = AwayPeriod(
        building_id=building_id, setpoint_c=float(setpoint_c), start_ts=int(start_ts),
        end_ts=int(end_ts), cancelled_ts=None, created_by=actor, created_ts=int(now_ts),
    )  # fmt: skip
    session.add(row)
    session.flush()
    add_audit(
        session, building_id=building_id, actor=actor, setting="away", old=None,
        new=away_json(row), at_ts=now_ts,
    )  # fmt: skip
    return row


def list_away(session: Session, *, building_id: str, after_ts: int) -> list[AwayPeriod]:
    """Away periods not cancelled that end after ``after_ts``, in order of start."""
    stmt = (
        select(AwayPeriod)
        .where(
            AwayPeriod.building_id == building_id,
            AwayPeriod.cancelled_ts.is_(None),
            AwayPeriod.end_ts > after_ts,
        )
        .order_by(AwayPeriod.start_ts, AwayPeriod.id)
    )
    return list(session.scalars(stmt))


def cancel_away(
    session: Session, *, building_id: str, away_id: int, actor: str, now_ts: int
) -> AwayPeriod | None:
    """Cancel an away period (None when there is no such live period). Audited."""
    row = session.get(AwayPeriod, away_id)
    if row is None or row.building_id != building_id or row.cancelled_ts is not None:
        return None
    row.cancelled_ts = int(now_ts)
    add_audit(
        session, building_id=building_id, actor=actor, setting="away", old=away_json(row),
        new=None, at_ts=now_ts,
    )  # fmt: skip
    session.flush()
    return row


def away_json(row: AwayPeriod) -> dict[str, Any]:
    return {"id": row.id, "setpoint_c": row.setpoint_c, "start_ts": row.start_ts,
            "end_ts": row.end_ts}  # fmt: skip


def overrides(session: Session, *, building_id: str, start_ts: int, end_ts: int) -> Overrides:
    """Holds (cut at their ``ended_ts``) and live away periods overlapping [start, end)."""
    return overrides_many(session, building_ids=[building_id], start_ts=start_ts, end_ts=end_ts)[
        building_id
    ]


def overrides_many(
    session: Session, *, building_ids: Sequence[str], start_ts: int, end_ts: int
) -> dict[str, Overrides]:
    """:func:`overrides` of many buildings: one statement for the holds and one for the
    away periods (per :data:`~service.repo._sql.IN_MAX` ids)."""
    holds: dict[str, list[tuple[int, int, float]]] = {b: [] for b in building_ids}
    away: dict[str, list[tuple[int, int, float]]] = {b: [] for b in building_ids}
    for part in id_slices(list(holds)):
        hold_rows = session.execute(
            select(Hold.building_id, Hold.start_ts, Hold.end_ts, Hold.ended_ts, Hold.setpoint_c)
            .where(
                id_in(session, Hold.building_id, part),
                Hold.start_ts < end_ts,
                Hold.end_ts > start_ts,
            )
            .order_by(Hold.building_id, Hold.id.desc())
        )
        for b, start, stop, ended, value in hold_rows:
            end = stop if ended is None else min(stop, ended)
            if end > start:
                holds[b].append((int(start), int(end), float(value)))
        away_rows = session.execute(
            select(AwayPeriod.building_id, AwayPeriod.start_ts, AwayPeriod.end_ts,
                   AwayPeriod.setpoint_c)
            .where(
                id_in(session, AwayPeriod.building_id, part), AwayPeriod.cancelled_ts.is_(None),
                AwayPeriod.end_ts > start_ts, AwayPeriod.start_ts < end_ts,
            )
            .order_by(AwayPeriod.building_id, AwayPeriod.start_ts, AwayPeriod.id)
        )  # fmt: skip
        for b, start, stop, value in away_rows:
            away[b].append((int(start), int(stop), float(value)))
    return {b: Overrides(tuple(holds[b]), tuple(away[b])) for b in holds}


def store_prices(
    session: Session,
    *,
    building_id: str,
    prices: Sequence[tuple[int, float]],
    actor: str,
    now_ts: int,
) -> int:
    """Upsert hourly prices (hour start, $/kWh); the newest value of an hour wins. The
    change is audited as one entry (hours, first and last hour)."""
    rows = [
        {"building_id": building_id, "hour_ts": int(ts), "usd_per_kwh": float(p),
         "received_ts": int(now_ts)}
        for ts, p in prices
    ]  # fmt: skip
    table = EnergyPrice.__table__
    assert isinstance(table, Table)
    upsert_rows(session, table, rows, keys=("building_id", "hour_ts"))
    hours = sorted(int(ts) for ts, _ in prices)
    add_audit(
        session, building_id=building_id, actor=actor, setting="prices", old=None,
        new={"hours": len(hours), "first_ts": hours[0], "last_ts": hours[-1]}, at_ts=now_ts,
    )  # fmt: skip
    session.flush()
    return len(rows)


def hourly_prices(
    session: Session, *, building: Building, start_ts: int, hours: int
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """($/kWh per hour, posted?) for ``hours`` hours from ``start_ts``; hours without a
    posted price get the building's flat w_e."""
    return hourly_prices_many(session, buildings=[building], start_ts=start_ts, hours=hours)[
        building.id
    ]


def hourly_prices_many(
    session: Session, *, buildings: Sequence[Building], start_ts: int, hours: int
) -> dict[str, tuple[NDArray[np.float64], NDArray[np.bool_]]]:
    """:func:`hourly_prices` of many buildings in one statement (per ``IN_MAX`` ids)."""
    out = {b.id: (np.full(hours, float(b.w_e)), np.zeros(hours, dtype=bool)) for b in buildings}
    for part in id_slices(list(out)):
        stmt = select(EnergyPrice.building_id, EnergyPrice.hour_ts, EnergyPrice.usd_per_kwh).where(
            id_in(session, EnergyPrice.building_id, part),
            EnergyPrice.hour_ts >= start_ts,
            EnergyPrice.hour_ts < start_ts + hours * HOUR_S,
        )
        for b, ts, value in session.execute(stmt):
            price, posted = out[b]
            k = (int(ts) - start_ts) // HOUR_S
            price[k], posted[k] = float(value), True
    return out


def update_settings(
    session: Session, *, building: Building, changes: Mapping[str, Any], actor: str, now_ts: int
) -> dict[str, Any]:
    """Set home settings (columns in :data:`SETTING_COLUMNS`); each change is audited.

    Returns the settings that changed, with their new values.
    """
    changed = {}
    for name, value in changes.items():
        if name not in SETTING_COLUMNS:
            raise KeyError(name)
        old = getattr(building, name)
        if old == value:
            continue
        setattr(building, name, value)
        add_audit(
            session, building_id=building.id, actor=actor, setting=name, old=old, new=value,
            at_ts=now_ts,
        )  # fmt: skip
        changed[name] = value
    if changed:
        building.updated_ts = now_ts
    session.flush()
    return changed
