"""``…/hold``: a homeowner's temporary setpoint, planned around by the MPC until it ends."""

from typing import Annotated

from fastapi import APIRouter, Depends, Response

from controller.units import HOUR_S
from service.actions import comfort_setpoint_c
from service.api.auth import PRICE
from service.api.deps import Access, ClockDep, SessionDep, building_access
from service.api.home_schemas import HOLD_MAX_DAYS, HoldIn, HoldOut
from service.api.problem import ProblemError, problem_responses
from service.core.errors import FieldError, InvalidError
from service.core.timeutil import iso, to_epoch
from service.db.models import Building, Hold
from service.plan_events import notify_plans_changed
from service.repo.home import active_hold, end_hold, start_hold


def next_schedule_change(building: Building, now_ts: int) -> int | None:
    """Start of the first hour after ``now_ts`` whose comfort setpoint differs from now's
    (within a day), or None for a flat schedule."""
    current = comfort_setpoint_c(building, now_ts)
    hour = now_ts // HOUR_S * HOUR_S
    for k in range(1, 25):
        if comfort_setpoint_c(building, hour + k * HOUR_S) != current:
            return hour + k * HOUR_S
    return None


def _out(row: Hold, now_ts: int) -> HoldOut:
    end = row.end_ts if row.ended_ts is None else min(row.end_ts, row.ended_ts)
    return HoldOut(
        id=row.id, setpoint_c=row.setpoint_c, start=iso(row.start_ts), end=iso(end),
        active=row.start_ts <= now_ts < end,
    )  # fmt: skip


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "hold"])
    access_dep = Annotated[Access, Depends(building_access(PRICE, single=single))]

    @router.get("/hold", response_model=HoldOut, responses=problem_responses(404))
    def read_hold(access: access_dep, session: SessionDep, clock: ClockDep) -> HoldOut:
        """The hold in force now (404 when there is none)."""
        now = clock.now_ts()
        row = active_hold(session, building_id=access.building.id, at_ts=now)
        if row is None:
            raise ProblemError(404, "no hold is active")
        return _out(row, now)

    @router.post(
        "/hold", status_code=201, response_model=HoldOut, responses=problem_responses(400, 415)
    )
    def post_hold(
        body: HoldIn, access: access_dep, session: SessionDep, clock: ClockDep
    ) -> HoldOut:
        """Hold a setpoint from now until ``end`` (at most 7 days), or until the next change
        of the comfort schedule; replaces a hold in force. Audited."""
        now = clock.now_ts()
        b = access.building
        if body.end is None:
            end = next_schedule_change(b, now)
            if end is None:
                raise InvalidError(
                    "the comfort schedule never changes",
                    [FieldError("end", "required: the comfort schedule has no next change")],
                )
        else:
            end = to_epoch(body.end)
        if end <= now:
            raise InvalidError("the hold would end before it starts",
                               [FieldError("end", f"must be after now ({iso(now)})")])  # fmt: skip
        if end - now > HOLD_MAX_DAYS * 24 * HOUR_S:
            raise InvalidError(
                "holds are limited so that none lasts forever by accident",
                [FieldError("end", f"must be at most {HOLD_MAX_DAYS} days after now ({iso(now)})")],
            )
        row = start_hold(
            session, building_id=b.id, setpoint_c=body.setpoint_c, start_ts=now, end_ts=end,
            actor=access.principal.key_id,
        )  # fmt: skip
        session.commit()
        notify_plans_changed([b.id])
        return _out(row, now)

    @router.delete("/hold", status_code=204, responses=problem_responses(404))
    def delete_hold(access: access_dep, session: SessionDep, clock: ClockDep) -> Response:
        """End the hold in force now; the plan returns to optimising. Audited."""
        row = end_hold(
            session, building_id=access.building.id, at_ts=clock.now_ts(),
            actor=access.principal.key_id,
        )  # fmt: skip
        if row is None:
            raise ProblemError(404, "no hold is active")
        session.commit()
        notify_plans_changed([access.building.id])
        return Response(status_code=204)

    return router
