"""API-key authentication and role/building authorisation (no FastAPI wiring here).

Roles: ``gateway`` posts telemetry and forecasts and reads the action; ``homeowner`` reads
the action and reads/sets w_c; ``operator`` may do everything, for its building or, when
created without one, for all buildings. Keys are never logged: only their public id.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Collection, Mapping
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from service.api.auth_cache import UNKNOWN, PrincipalCache, Verified
from service.api.principal import Principal
from service.api.problem import ProblemError
from service.repo.keys import split_token, verify_key

log = logging.getLogger("bldgctl.auth")

GATEWAY, HOMEOWNER, OPERATOR = "gateway", "homeowner", "operator"
READ_ACTION = frozenset({GATEWAY, HOMEOWNER, OPERATOR})
POST_DATA = frozenset({GATEWAY, OPERATOR})
PRICE = frozenset({HOMEOWNER, OPERATOR})
OPERATOR_ONLY = frozenset({OPERATOR})
_CHALLENGE = 'Bearer realm="bldgctl"'
_PUBLIC_ID = re.compile(r"[0-9a-f]{12}")


def _unauthorized(detail: str, error: str) -> ProblemError:
    return ProblemError(
        401,
        detail,
        slug="unauthorized",
        headers={"WWW-Authenticate": f'{_CHALLENGE}, error="{error}"'},
    )


def bearer_token(authorization: str | None) -> str:
    """The key of an ``Authorization: Bearer <key>`` header; 401 when there is none."""
    if not authorization:
        raise ProblemError(
            401,
            "missing API key: send Authorization: Bearer <key>",
            slug="unauthorized",
            headers={"WWW-Authenticate": _CHALLENGE},
        )
    scheme, _, token = authorization.partition(" ")
    token = token.strip()
    if scheme.lower() != "bearer" or not token:
        raise _unauthorized("the Authorization header must be 'Bearer <key>'", "invalid_request")
    return token


def _refused(token: str) -> ProblemError:
    parts = split_token(token)
    # Only a well-formed public id is logged, never anything that might be a secret.
    key_id = parts[0] if parts and _PUBLIC_ID.fullmatch(parts[0]) else "<malformed>"
    log.info("rejected API key id=%s", key_id)
    return _unauthorized("unknown or revoked API key", "invalid_token")


def _verify(session: Session, token: str) -> Verified:
    row = verify_key(session, token=token)
    if row is None:
        return None, None
    return Principal(key_id=row.id, role=row.role, building_id=row.building_id), row.key_hash


def verify_in_database(factory: sessionmaker[Session], token: str) -> Verified:
    """The database's (principal or None, stored hash) of ``token``, in a new session."""
    with factory() as session:
        return _verify(session, token)


def authenticate(
    session: Session,
    authorization: str | None,
    cache: PrincipalCache | None = None,
    scope: Mapping[str, Any] | None = None,
) -> Principal:
    """The principal of an ``Authorization: Bearer <key>`` header; 401 otherwise.

    With a ``cache``, a key it knows needs no database read (``scope``: the request's,
    so that a check already made for it is not made twice).
    """
    token = bearer_token(authorization)
    found = UNKNOWN if cache is None else cache.lookup(token, scope)
    if found is UNKNOWN:
        generation = 0 if cache is None else cache.generation()
        principal, stored_hash = _verify(session, token)
        if cache is not None:
            cache.store(token, principal, stored_hash, generation)
        found = principal
    if not isinstance(found, Principal):
        raise _refused(token)
    return found


async def authenticate_async(
    factory: sessionmaker[Session],
    authorization: str | None,
    cache: PrincipalCache,
    scope: Mapping[str, Any] | None = None,
) -> Principal:
    """:func:`authenticate` from the event loop: a key the cache knows costs no I/O; any
    other is verified against the database in the threadpool (once for concurrent
    requests with the same key)."""
    token = bearer_token(authorization)
    found = cache.lookup(token, scope)
    if found is UNKNOWN:
        found = await cache.verify(token, lambda: verify_in_database(factory, token))
    if not isinstance(found, Principal):
        raise _refused(token)
    return found


def require_role(principal: Principal, roles: Collection[str]) -> None:
    """403 unless the principal's role is one of ``roles``."""
    if principal.role not in roles:
        log.info("key id=%s role=%s refused: needs %s", principal.key_id, principal.role, roles)
        raise ProblemError(
            403, f"a {principal.role} key may not do this (needs {', '.join(sorted(roles))})",
            slug="forbidden",
        )  # fmt: skip


def require_building(principal: Principal, building_id: str) -> None:
    """403 unless the principal may act on ``building_id``."""
    if not principal.may_access(building_id):
        log.info("key id=%s refused for building %s", principal.key_id, building_id)
        raise ProblemError(403, "this key belongs to another building", slug="forbidden")
