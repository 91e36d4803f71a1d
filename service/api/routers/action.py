"""``…/action``: what the gateway applies now, from stored plans only (never the solver).

The hottest route: every gateway polls it. It is async; an answer for "now" comes from
the in-process :class:`~service.api.action_cache.ActionCache` (no database read), and a
miss, or an explicit ``?at=``, reads the database in the threadpool, so the event loop
never waits for the database.
"""

import hashlib
import json
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from service.actions import current_action_span
from service.api.action_cache import ActionCache, CachedAction
from service.api.auth import READ_ACTION
from service.api.deps import ScopedAccess, scoped_access
from service.api.problem import ProblemError
from service.api.schemas import IsoDatetime
from service.core.clock import Clock
from service.core.errors import NotFoundError
from service.core.metrics import Metrics
from service.core.settings import Settings
from service.core.timeutil import to_epoch
from service.repo.buildings import get_building


def etag_matches(header: str | None, etag: str) -> bool:
    """Whether an If-None-Match header (weak or strong tags, or ``*``) names ``etag``."""
    if not header:
        return False
    tags = [t.strip() for t in header.split(",")]
    return "*" in tags or any(t.removeprefix("W/") == etag for t in tags)


def load_action(
    factory: sessionmaker[Session],
    building_id: str,
    at_ts: int,
    carry_over_h: int,
    setpoint_step_c: float | None = None,
) -> CachedAction:
    """The serialized action at ``at_ts`` and the span it is exact for (database; 404);
    setpoints rounded to ``setpoint_step_c`` (°C)."""
    with factory() as session:
        try:
            building = get_building(session, building_id=building_id)
        except NotFoundError as exc:
            raise ProblemError(404, str(exc)) from None
        action, (lo, hi) = current_action_span(
            session, building=building, at_ts=at_ts, carry_over_h=carry_over_h,
            setpoint_step_c=setpoint_step_c,
        )  # fmt: skip
    body = json.dumps(action.as_json(), separators=(",", ":"), sort_keys=True).encode()
    etag = '"' + hashlib.sha256(body).hexdigest()[:32] + '"'
    return CachedAction(body=body, etag=etag, source=action.source, lo_ts=lo, hi_ts=hi)


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "action"])
    access_dep = Annotated[ScopedAccess, Depends(scoped_access(READ_ACTION, single=single))]

    @router.get("/action", responses={304: {"description": "Not modified (If-None-Match)."}})
    async def read_action(
        request: Request,
        access: access_dep,
        at: Annotated[IsoDatetime | None, Query(description="Default: now.")] = None,
    ) -> Response:
        """The action valid at ``at``: the stored plan's, or the comfort-schedule fallback.

        Carries an ETag; send it back in If-None-Match to get 304 while nothing changed.
        """
        state = request.app.state
        settings: Settings = state.settings
        clock: Clock = state.clock
        carry = settings.action.carry_over_h
        factory = state.sessionmaker
        bid = access.building_id
        if at is not None:  # a chosen time: always from the database
            at_ts = to_epoch(at)
            found = await run_in_threadpool(
                load_action, factory, bid, at_ts, carry, settings.setpoint_step_c
            )
        else:
            now = clock.now_ts()
            cache: ActionCache = state.action_cache
            step = settings.setpoint_step_c
            found = await cache.get_or_load(
                bid, carry, now, lambda: load_action(factory, bid, now, carry, step)
            )
        return action_response(found, settings, state.metrics, request.headers.get("if-none-match"))

    return router


def action_response(
    found: CachedAction, settings: Settings, metrics: Metrics, if_none_match: str | None
) -> Response:
    """The response for ``found`` (304 when If-None-Match has its ETag); counts fallbacks."""
    if found.source == "fallback":
        metrics.fallback_actions.inc()
    return build_action_response(found, settings, etag_matches(if_none_match, found.etag))


def build_action_response(found: CachedAction, settings: Settings, not_modified: bool) -> Response:
    """The 200 (or, ``not_modified``, 304) for ``found``, counting nothing.

    The one place both the route and :mod:`service.api.fast_action` build it."""
    headers = {
        "ETag": found.etag,
        "Cache-Control": f"private, max-age={settings.action.max_age_s}, must-revalidate",
        "Vary": "Authorization",
    }
    if not_modified:
        return Response(status_code=304, headers=headers)
    return Response(found.body, media_type="application/json", headers=headers)
