"""The dashboard: its page at ``/dashboard`` and the read-only JSON it draws, ``/v1/dashboard``.

The page never carries a key in a URL: it asks for one, keeps it in ``sessionStorage``
and sends it as ``Authorization: Bearer`` from ``fetch``. Roles are the API's: a
homeowner key reads its building's plan (with the newest indoor reading and its comfort
settings) and gets the home's own page, which calls only what that key may use (w_c,
hold, away, the comfort settings, savings); telemetry, KPIs, parameters, fallback events
and the fleet are operator-only (403 otherwise).
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, Query, Request, Response
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from controller.units import HOUR_S
from service.api.auth import OPERATOR_ONLY, PRICE, Principal
from service.api.deps import (
    Access,
    ClockDep,
    PrincipalDep,
    SessionDep,
    SettingsDep,
    building_access,
    role_access,
)
from service.api.paging import (
    BuildingAfter,
    BuildingLimit,
    buildings_page,
    link_next,
    relative_url,
)
from service.api.problem import ProblemError, problem_responses
from service.api.schemas import IsoDatetime
from service.core.errors import FieldError
from service.core.timeutil import to_epoch
from service.dashboard import STATIC_DIR
from service.dashboard.fleet import FRESH_S, fleet_rows
from service.dashboard.history import fallback_events, param_history
from service.dashboard.plan import plan_view
from service.dashboard.series import kpis_between, telemetry_window
from service.repo.telemetry import sample_span

DAY_S = 24 * HOUR_S
LATEST_TS = 4_102_444_800  # 2100-01-01: later windows are typos, not data
# The page loads its own scripts, styles and data only; nothing inline, nothing external.
PAGE_HEADERS = {
    "Content-Security-Policy": (
        "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
        "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cache-Control": "no-cache",
}

router = APIRouter(prefix="/v1/dashboard", tags=["dashboard"])
OperatorAccess = Annotated[Access, Depends(building_access(OPERATOR_ONLY, single=False))]
PriceAccess = Annotated[Access, Depends(building_access(PRICE, single=False))]
OperatorDep = Annotated[Principal, Depends(role_access(OPERATOR_ONLY))]
Days = Annotated[int, Query(ge=1, le=31, description="Length of the window, days.")]
Until = Annotated[IsoDatetime | None, Query(alias="to", description="Window end (default: now).")]
_BUILDING = "/buildings/{building_id}"


def _window(days: int, until: datetime | None, now_ts: int) -> tuple[int, int]:
    """[start, end) in epoch s: ``days`` whole days ending with the hour holding ``to``."""
    at = to_epoch(until) if until else now_ts
    if not 0 <= at < LATEST_TS:
        raise ProblemError(
            422, "to: must lie between 1970 and 2100", slug="validation",
            errors=[FieldError("to", "must lie between 1970 and 2100")],
        )  # fmt: skip
    end = at // HOUR_S * HOUR_S + HOUR_S
    return end - days * DAY_S, end


@router.get("/whoami")
def whoami(principal: PrincipalDep) -> dict[str, Any]:
    """The key's public id, role and building scope (None: every building)."""
    return {
        "key_id": principal.key_id,
        "role": principal.role,
        "building_id": principal.building_id,
    }


@router.get("/fleet")
def fleet(
    request: Request,
    response: Response,
    principal: OperatorDep,
    session: SessionDep,
    clock: ClockDep,
    limit: BuildingLimit = 200,
    after: BuildingAfter = None,
) -> dict[str, Any]:
    """The buildings the operator key may see, with their state, by id and paged: ``next``
    (and a relative ``Link: <…>; rel="next"`` header) names the next page, null on the
    last."""
    only = None if principal.building_id is None else [principal.building_id]
    page, cursor = buildings_page(session, only_ids=only, after_id=after, limit=limit)
    rows = fleet_rows(session, page, now_ts=clock.now_ts())
    nxt = None if cursor is None else relative_url(request, after=cursor)
    link_next(response, nxt)
    return {"fresh_after_s": FRESH_S, "buildings": rows, "next": nxt}


@router.get(_BUILDING + "/telemetry")
def telemetry(
    access: OperatorAccess,
    session: SessionDep,
    clock: ClockDep,
    days: Days = 7,
    until: Until = None,
) -> dict[str, Any]:
    """Hourly indoor and outdoor temperature, target and powers over the window."""
    start, end = _window(days, until, clock.now_ts())
    return telemetry_window(session, building=access.building, start_ts=start, end_ts=end)


@router.get(_BUILDING + "/kpis")
def kpis(
    access: OperatorAccess,
    session: SessionDep,
    clock: ClockDep,
    days: Days = 7,
    until: Until = None,
) -> dict[str, Any]:
    """Cost, energy and discomfort (Eq. 7) over the window and over all stored telemetry."""
    start, end = _window(days, until, clock.now_ts())
    b = access.building
    span = sample_span(session, building_id=b.id)
    if span is None:
        return {"building_id": b.id, "window": None, "all": None}
    # Hours before the first or after the last sample are not "missing": leave them out.
    first, last = span[0], span[1] + 1
    window = None
    if start < last and end > first:
        window = kpis_between(
            session, building=b, start_ts=max(start, first), end_ts=min(end, last)
        )
    return {
        "building_id": b.id,
        "window": window,
        "all": kpis_between(session, building=b, start_ts=first, end_ts=last),
    }


@router.get(_BUILDING + "/params")
def params(
    access: OperatorAccess, session: SessionDep,
    limit: Annotated[int, Query(ge=1, le=5000)] = 500,
) -> dict[str, Any]:  # fmt: skip
    """The newest parameter versions, oldest first, as one column per parameter."""
    return param_history(session, building_id=access.building.id, limit=limit)


@router.get(_BUILDING + "/events")
def events(
    access: OperatorAccess,
    session: SessionDep,
    clock: ClockDep,
    days: Days = 7,
    until: Until = None,
) -> dict[str, Any]:
    """Spans of hours without an MPC plan over the window, with their reasons."""
    start, end = _window(days, until, clock.now_ts())
    return fallback_events(session, building=access.building, start_ts=start, end_ts=end)


@router.get(_BUILDING + "/plan")
def plan(
    access: PriceAccess, session: SessionDep, clock: ClockDep, settings: SettingsDep
) -> dict[str, Any]:
    """The plan the gateway gets now, with the comfort target and the prices."""
    return plan_view(
        session,
        building=access.building,
        at_ts=clock.now_ts(),
        carry_over_h=settings.action.carry_over_h,
    )


def _page() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html", headers=PAGE_HEADERS)


def _to_page() -> RedirectResponse:
    return RedirectResponse("../dashboard", status_code=308)


def install(app: FastAPI) -> None:
    """Add the JSON routes, the page at ``/dashboard`` and its files at ``/dashboard/static``."""
    app.include_router(router, responses=problem_responses(401, 403, 404, 413, 422, 429))
    app.add_api_route("/dashboard", _page, methods=["GET"], include_in_schema=False)
    app.add_api_route(
        "/dashboard/",
        _to_page,
        methods=["GET"],
        include_in_schema=False,
    )
    app.mount("/dashboard/static", StaticFiles(directory=STATIC_DIR), name="dashboard-static")
