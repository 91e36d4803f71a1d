"""API keys: ``bldg_<key id>_<secret>``; only the SHA-256 of the whole key is stored.

The key id is public (logs, audit entries, ``keys list``); the secret never leaves the
process that created it except once, to whoever asked for it.

Processes that cache authentication (the API) register :func:`add_key_listener`: once a
session that created or revoked keys commits, each listener hears the key ids, so a
revocation takes effect in this process at once (other processes: see their caches).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
import threading
from collections.abc import Callable

from sqlalchemy import event, select
from sqlalchemy.orm import Session

from service.core.errors import InvalidError, NotFoundError
from service.db.models import ApiKey
from service.db.session import now_ts
from service.repo.buildings import get_building

ROLES: tuple[str, ...] = ("gateway", "homeowner", "operator")
PREFIX = "bldg"
log = logging.getLogger("bldgctl.keys")

KeyListener = Callable[[frozenset[str]], None]
_PENDING = "bldgctl_key_changes"  # Session.info: key ids created or revoked, uncommitted
_lock = threading.Lock()
_listeners: list[KeyListener] = []


def add_key_listener(fn: KeyListener) -> None:
    """Call ``fn(key_ids)`` after each commit that created or revoked keys (idempotent)."""
    with _lock:
        if fn not in _listeners:
            _listeners.append(fn)


def remove_key_listener(fn: KeyListener) -> None:
    with _lock:
        if fn in _listeners:
            _listeners.remove(fn)


def _changed(session: Session, key_id: str) -> None:
    session.info.setdefault(_PENDING, set()).add(key_id)


@event.listens_for(Session, "after_commit")
def _after_commit(session: Session) -> None:
    ids = session.info.pop(_PENDING, None)
    if not ids:
        return
    with _lock:
        listeners = tuple(_listeners)
    for fn in listeners:
        try:
            fn(frozenset(ids))
        except Exception:  # the commit has happened; a cache still expires on its own
            log.exception("key-change listener %r failed", fn)


@event.listens_for(Session, "after_rollback")
def _after_rollback(session: Session) -> None:
    session.info.pop(_PENDING, None)


def key_hash(token: str) -> str:
    """The stored form of a key: SHA-256 hex of the whole token."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def split_token(token: str) -> tuple[str, str] | None:
    """(key id, secret) of a well-formed key, else None."""
    parts = token.split("_", 2)
    if len(parts) != 3 or parts[0] != PREFIX or not parts[1] or not parts[2]:
        return None
    return parts[1], parts[2]


def create_key(
    session: Session,
    *,
    role: str,
    building_id: str | None = None,
    label: str | None = None,
    created_ts: int | None = None,
) -> tuple[ApiKey, str]:
    """A new key of ``role`` (scoped to ``building_id`` if given): (stored row, full key).

    Gateway and homeowner keys always belong to one building; operator keys without a
    building may act on all buildings.
    """
    if role not in ROLES:
        raise InvalidError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    if building_id is None and role != "operator":
        raise InvalidError(f"a {role} key needs a building")
    if building_id is not None:
        get_building(session, building_id=building_id)
    key_id = secrets.token_hex(6)
    token = f"{PREFIX}_{key_id}_{secrets.token_urlsafe(32)}"
    row = ApiKey(
        id=key_id,
        key_hash=key_hash(token),
        role=role,
        building_id=building_id,
        label=label,
        created_ts=now_ts() if created_ts is None else created_ts,
        revoked_ts=None,
    )
    session.add(row)
    session.flush()
    _changed(session, key_id)
    return row, token


def verify_key(session: Session, *, token: str) -> ApiKey | None:
    """The active key matching ``token``, or None (unknown, malformed or revoked)."""
    parts = split_token(token)
    if parts is None:
        return None
    row = session.get(ApiKey, parts[0])
    # Compare in constant time even for unknown ids, so timing says nothing.
    expected = row.key_hash if row is not None else "0" * 64
    if not hmac.compare_digest(expected, key_hash(token)) or row is None:
        return None
    return None if row.revoked_ts is not None else row


def revoke_key(session: Session, *, key_id: str, revoked_ts: int | None = None) -> ApiKey:
    """Revoke a key (idempotent); NotFoundError for an unknown id."""
    row = session.get(ApiKey, key_id)
    if row is None:
        raise NotFoundError(f"no API key with id {key_id!r}")
    if row.revoked_ts is None:
        row.revoked_ts = now_ts() if revoked_ts is None else revoked_ts
        session.flush()
        _changed(session, key_id)
    return row


def list_keys(
    session: Session, *, active_only: bool = False, limit: int | None = None, offset: int = 0
) -> list[ApiKey]:
    """Keys, active and revoked (``active_only``: not revoked), oldest first; ``limit``
    of them from ``offset`` (None: all)."""
    stmt = select(ApiKey).order_by(ApiKey.created_ts, ApiKey.id)
    if active_only:
        stmt = stmt.where(ApiKey.revoked_ts.is_(None))
    return list(session.scalars(stmt.offset(offset).limit(limit)))


def has_operator_key(session: Session) -> bool:
    """Whether an active operator key exists (bootstrap check)."""
    stmt = select(ApiKey.id).where(ApiKey.role == "operator", ApiKey.revoked_ts.is_(None))
    return session.scalar(stmt.limit(1)) is not None
