"""``…/away``: vacation periods with a lower target; the plan pre-heats for the return."""

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query, Request, Response

from controller.units import HOUR_S
from service.api.auth import PRICE
from service.api.deps import MAX_INT32, Access, ClockDep, SessionDep, building_access
from service.api.home_schemas import AWAY_MAX_DAYS, AwayIn, AwayOut
from service.api.paging import AWAY_CURSOR, away_page, link_next, relative_url
from service.api.problem import ProblemError, problem_responses
from service.core.errors import FieldError, InvalidError
from service.core.timeutil import iso, to_epoch
from service.db.models import AwayPeriod
from service.plan_events import notify_plans_changed
from service.repo.home import add_away, cancel_away, list_away


def _out(row: AwayPeriod) -> AwayOut:
    return AwayOut(id=row.id, start=iso(row.start_ts), end=iso(row.end_ts),
                   setpoint_c=row.setpoint_c)  # fmt: skip


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "away"])
    access_dep = Annotated[Access, Depends(building_access(PRICE, single=single))]

    @router.get("/away", response_model=list[AwayOut])
    def read_away(
        request: Request, response: Response, access: access_dep, session: SessionDep,
        clock: ClockDep,
        limit: Annotated[int, Query(ge=1, le=500)] = 100,
        after: Annotated[
            str | None, Query(pattern=AWAY_CURSOR, description="Cursor from the Link header.")
        ] = None,
    ) -> list[AwayOut]:  # fmt: skip
        """Away periods that have not ended, in order, paged: a ``Link: <…>; rel="next"``
        header (relative) names the next page."""
        rows, cursor = away_page(
            session, building_id=access.building.id, after_ts=clock.now_ts(), cursor=after,
            limit=limit,
        )  # fmt: skip
        link_next(response, None if cursor is None else relative_url(request, after=cursor))
        return [_out(r) for r in rows]

    @router.post(
        "/away", status_code=201, response_model=AwayOut, responses=problem_responses(400, 415)
    )
    def post_away(
        body: AwayIn, access: access_dep, session: SessionDep, clock: ClockDep
    ) -> AwayOut:
        """Add an away period (at most 90 days, not overlapping another). Audited."""
        now = clock.now_ts()
        start, end = to_epoch(body.start), to_epoch(body.end)
        errors = []
        if end <= start:
            errors.append(FieldError("end", "must be after start"))
        elif end <= now:
            errors.append(FieldError("end", f"must be after now ({iso(now)})"))
        elif end - start > AWAY_MAX_DAYS * 24 * HOUR_S:
            errors.append(FieldError("end", f"must be at most {AWAY_MAX_DAYS} days after start"))
        for other in list_away(session, building_id=access.building.id, after_ts=now):
            if not errors and other.start_ts < end and start < other.end_ts:
                errors.append(FieldError("start", f"overlaps away period {other.id}"))
        if errors:
            raise InvalidError("invalid away period", errors)
        row = add_away(
            session, building_id=access.building.id, setpoint_c=body.setpoint_c,
            start_ts=start, end_ts=end, actor=access.principal.key_id, now_ts=now,
        )  # fmt: skip
        session.commit()
        notify_plans_changed([access.building.id])
        return _out(row)

    @router.delete("/away/{away_id}", status_code=204, responses=problem_responses(404))
    def delete_away(
        away_id: Annotated[int, Path(ge=1, le=MAX_INT32)], access: access_dep, session: SessionDep,
        clock: ClockDep,
    ) -> Response:  # fmt: skip
        """Cancel an away period. Audited."""
        row = cancel_away(
            session, building_id=access.building.id, away_id=away_id,
            actor=access.principal.key_id, now_ts=clock.now_ts(),
        )  # fmt: skip
        if row is None:
            raise ProblemError(404, f"no away period {away_id}")
        session.commit()
        notify_plans_changed([access.building.id])
        return Response(status_code=204)

    return router
