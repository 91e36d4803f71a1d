"""Typed FastAPI dependencies, in one place (``SessionDep``, ``PrincipalDep``, …).

Building-scoped endpoints take an :class:`Access` from :func:`building_access`, which
authenticates (401), checks the role (403), resolves the building (from the path, or the
only building for the short paths) and checks the key's building scope (403) before the
endpoint runs: order matters, so an unauthenticated caller learns nothing.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable, Collection, Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Path, Request
from sqlalchemy.orm import Session

from service.api.auth import (
    Principal,
    authenticate,
    authenticate_async,
    require_building,
    require_role,
)
from service.api.problem import ProblemError
from service.core.clock import Clock
from service.core.errors import NotFoundError
from service.core.metrics import Metrics
from service.core.settings import Settings
from service.db.models import Building
from service.repo.buildings import get_building, single_building_id

BUILDING_ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
#: Largest integer id or count a query or path accepts (an INTEGER column of either
#: back-end holds it); a larger one is a 422 naming the parameter, never a database error.
MAX_INT32 = 2**31 - 1


def get_db(request: Request) -> Iterator[Session]:
    """A session per request, closed afterwards (endpoints commit what they change)."""
    with request.app.state.sessionmaker() as session:
        yield session


# No I/O: async, so FastAPI does not hop to a worker thread for them.
async def get_settings(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


async def get_metrics(request: Request) -> Metrics:
    metrics: Metrics = request.app.state.metrics
    return metrics


async def get_clock(request: Request) -> Clock:
    """The app's clock: every "now" of the API reads it (wall, manual or accelerated)."""
    clock: Clock = request.app.state.clock
    return clock


SessionDep = Annotated[Session, Depends(get_db)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
ClockDep = Annotated[Clock, Depends(get_clock)]


def get_principal(request: Request, session: SessionDep) -> Principal:
    # The session opens a connection only if the key cache misses.
    cache = request.app.state.principal_cache
    principal = authenticate(session, request.headers.get("authorization"), cache, request.scope)
    request.app.state.rate_limiter.check(principal.key_id)
    return principal


PrincipalDep = Annotated[Principal, Depends(get_principal)]


@dataclass(frozen=True)
class Access:
    """An authorised caller and the building it acts on."""

    principal: Principal
    building: Building


def _load(session: Session, principal: Principal, building_id: str) -> Access:
    require_building(principal, building_id)
    try:
        return Access(principal, get_building(session, building_id=building_id))
    except NotFoundError as exc:
        raise ProblemError(404, str(exc)) from None


def building_access(roles: Collection[str], *, single: bool) -> Callable[..., Access]:
    """A dependency giving :class:`Access` for ``roles``.

    ``single=False``: the building is the ``{building_id}`` path parameter.
    ``single=True``: the daemon's only building (404 when there are none or several).
    """
    if single:

        def single_dep(principal: PrincipalDep, session: SessionDep) -> Access:
            require_role(principal, roles)
            building_id, count = single_building_id(session)
            if building_id is None:
                raise ProblemError(
                    404,
                    f"short paths serve a daemon with exactly one building; it has {count}: "
                    "use /v1/buildings/{id}/…",
                )
            return _load(session, principal, building_id)

        return single_dep

    def path_dep(
        building_id: Annotated[str, Path(pattern=BUILDING_ID_PATTERN, description="Building id.")],
        principal: PrincipalDep,
        session: SessionDep,
    ) -> Access:
        require_role(principal, roles)
        return _load(session, principal, building_id)

    return path_dep


@dataclass(frozen=True)
class ScopedAccess:
    """An authorised caller and the id of the building it acts on (not yet loaded: a
    cached answer needs no row; whoever loads it answers 404 if it is gone)."""

    principal: Principal
    building_id: str


def scoped_access(
    roles: Collection[str], *, single: bool
) -> Callable[..., Awaitable[ScopedAccess]]:
    """:func:`building_access` without blocking the event loop: async, and free of
    database reads when the key and (short paths) the only building are cached. The
    checks run in the same order: 401, 403 role, 404 no single building, 403 scope."""
    if single:

        async def single_dep(request: Request) -> ScopedAccess:
            principal = await _principal_async(request)
            require_role(principal, roles)
            factory = request.app.state.sessionmaker

            def count() -> tuple[str | None, int]:
                with factory() as session:
                    return single_building_id(session)

            building_id, n = await request.app.state.action_cache.single_building(count)
            if building_id is None:
                raise ProblemError(
                    404,
                    f"short paths serve a daemon with exactly one building; it has {n}: "
                    "use /v1/buildings/{id}/…",
                )
            require_building(principal, building_id)
            return ScopedAccess(principal, building_id)

        return single_dep

    async def path_dep(
        request: Request,
        building_id: Annotated[str, Path(pattern=BUILDING_ID_PATTERN, description="Building id.")],
    ) -> ScopedAccess:
        principal = await _principal_async(request)
        require_role(principal, roles)
        require_building(principal, building_id)
        return ScopedAccess(principal, building_id)

    return path_dep


async def _principal_async(request: Request) -> Principal:
    state = request.app.state
    header = request.headers.get("authorization")
    principal = await authenticate_async(
        state.sessionmaker, header, state.principal_cache, request.scope
    )
    state.rate_limiter.check(principal.key_id)
    return principal


def role_access(roles: Collection[str]) -> Callable[..., Principal]:
    """A dependency for endpoints without a building: authenticate and check the role."""

    def dep(principal: PrincipalDep) -> Principal:
        require_role(principal, roles)
        return principal

    return dep
