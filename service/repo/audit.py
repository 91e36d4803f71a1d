"""Audit log of setting changes: who (API key id or ``cli``), when, old and new value."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.db.models import AuditLog
from service.db.session import now_ts


def add_audit(
    session: Session,
    *,
    building_id: str,
    actor: str,
    setting: str,
    old: Any,
    new: Any,
    at_ts: int | None = None,
) -> AuditLog:
    """Append one audit entry (never updated afterwards)."""
    entry = AuditLog(
        building_id=building_id,
        actor=actor,
        setting=setting,
        old_value=old,
        new_value=new,
        at_ts=now_ts() if at_ts is None else at_ts,
    )
    session.add(entry)
    session.flush()
    return entry


def list_audit(session: Session, *, building_id: str, setting: str | None = None) -> list[AuditLog]:
    """Entries of one building, oldest first."""
    stmt = select(AuditLog).where(AuditLog.building_id == building_id)
    if setting is not None:
        stmt = stmt.where(AuditLog.setting == setting)
    return list(session.scalars(stmt.order_by(AuditLog.id)))
