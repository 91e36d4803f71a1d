"""``…/action``: what the gateway applies now, from stored plans only (never the solver)."""

import hashlib
import json
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, Response

from service.actions import current_action
from service.api.auth import READ_ACTION
from service.api.deps import (
    Access,
    ClockDep,
    MetricsDep,
    SessionDep,
    SettingsDep,
    building_access,
)
from service.api.schemas import IsoDatetime
from service.timeutil import to_epoch


def _etag_matches(header: str | None, etag: str) -> bool:
    if not header:
        return False
    tags = [t.strip() for t in header.split(",")]
    return "*" in tags or any(t.removeprefix("W/") == etag for t in tags)


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "action"])
    access_dep = Annotated[Access, Depends(building_access(READ_ACTION, single=single))]

    @router.get("/action", responses={304: {"description": "Not modified (If-None-Match)."}})
    def read_action(
        request: Request, access: access_dep, session: SessionDep, settings: SettingsDep,
        metrics: MetricsDep, clock: ClockDep,
        at: Annotated[IsoDatetime | None, Query(description="Default: now.")] = None,
    ) -> Response:  # fmt: skip
        """The action valid at ``at``: the stored plan's, or the comfort-schedule fallback.

        Carries an ETag; send it back in If-None-Match to get 304 while nothing changed.
        """
        at_ts = to_epoch(at) if at else clock.now_ts()
        action = current_action(
            session, building=access.building, at_ts=at_ts,
            carry_over_h=settings.action_carry_over_h,
        )  # fmt: skip
        body = json.dumps(action.as_json(), separators=(",", ":"), sort_keys=True).encode()
        etag = '"' + hashlib.sha256(body).hexdigest()[:32] + '"'
        headers = {
            "ETag": etag,
            "Cache-Control": f"private, max-age={settings.action_max_age_s}, must-revalidate",
            "Vary": "Authorization",
        }
        if action.source == "fallback":
            metrics.fallback_actions.inc()
        if _etag_matches(request.headers.get("if-none-match"), etag):
            return Response(status_code=304, headers=headers)
        return Response(body, media_type="application/json", headers=headers)

    return router
