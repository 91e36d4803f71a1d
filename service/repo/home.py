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

from controller.resample import HOUR_S
from service.db.models import AwayPeriod, Building, EnergyPrice, Hold
from service.repo._sql import upsert_rows
from service.repo.audit import add_audit

#: Building columns of the home settings (PATCH /v1/buildings/{id}).
SETTING_COLUMNS = (
    "power_cap_kw",
    "bh_lockout_above_c",
    "hp_lockout_below_c",
    "hp_min_kw",
    "comfort_band_c",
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
    holds = session.scalars(
        select(Hold)
        .where(Hold.building_id == building_id, Hold.start_ts < end_ts, Hold.end_ts > start_ts)
        .order_by(Hold.id.desc())
    )
    hold_rows = []
    for h in holds:
        end = h.end_ts if h.ended_ts is None else min(h.end_ts, h.ended_ts)
        if end > h.start_ts:
            hold_rows.append((int(h.start_ts), int(end), float(h.setpoint_c)))
    away_rows = [
        (int(a.start_ts), int(a.end_ts), float(a.setpoint_c))
        for a in list_away(session, building_id=building_id, after_ts=start_ts)
        if a.start_ts < end_ts
    ]
    return Overrides(tuple(hold_rows), tuple(away_rows))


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
    stmt = select(EnergyPrice.hour_ts, EnergyPrice.usd_per_kwh).where(
        EnergyPrice.building_id == building.id,
        EnergyPrice.hour_ts >= start_ts,
        EnergyPrice.hour_ts < start_ts + hours * HOUR_S,
    )
    price = np.full(hours, float(building.w_e))
    posted = np.zeros(hours, dtype=bool)
    for ts, value in session.execute(stmt):
        k = (int(ts) - start_ts) // HOUR_S
        price[k], posted[k] = float(value), True
    return price, posted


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
