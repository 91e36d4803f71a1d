"""``…/cycle``: run the hourly cycle for one building and hour now (operators).

The cycle runs in a worker thread, so the event loop keeps answering (``/action`` reads
stored plans and never waits for the solver).
"""

from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from pydantic import BaseModel, ConfigDict, Field

from service.api.auth import OPERATOR_ONLY
from service.api.deps import Access, ClockDep, MetricsDep, SettingsDep, building_access
from service.api.problem import problem_responses
from service.api.schemas import IsoDatetime
from service.core.clock import hour_floor
from service.core.timeutil import iso, to_epoch
from service.cycle.scheduling.metrics import observe
from service.cycle.scheduling.runner import CycleOutcome, run_cycle
from service.plan_events import notify_plans_changed


class CycleRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")

    at: IsoDatetime | None = Field(
        default=None, description="Any time in the hour to plan (default: the current hour)."
    )


def outcome_json(outcome: CycleOutcome) -> dict[str, Any]:
    """The response body: the action and what the cycle did, with its phase timings."""
    return {
        "building_id": outcome.building_id,
        "hour": iso(outcome.hour_ts),
        "source": outcome.source,
        "reason": outcome.reason,
        "param_version": outcome.param_version,
        "phases_s": outcome.phases_s,
        "total_s": outcome.total_s,
        "learning": outcome.learning,
        "action": outcome.action_json(),
    }


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "cycle"])
    access_dep = Annotated[Access, Depends(building_access(OPERATOR_ONLY, single=single))]

    @router.post("/cycle", responses=problem_responses(400, 415))
    async def post_cycle(
        request: Request, access: access_dep, settings: SettingsDep, clock: ClockDep,
        metrics: MetricsDep,
        body: Annotated[CycleRequest | None, Body()] = None,
        at: Annotated[IsoDatetime | None, Query(description="As the body's at.")] = None,
    ) -> dict[str, Any]:  # fmt: skip
        """Run the cycle for the hour holding ``at`` now and return its action.

        Uses only telemetry before the hour; learning never repeats an hour, and the
        hour's plan is replaced. ``phases_s`` gives the seconds spent in each phase.
        """
        when = body.at if body is not None and body.at is not None else at
        at_ts = to_epoch(when) if when is not None else hour_floor(clock.now_ts())
        outcome = await run_in_threadpool(
            run_cycle, request.app.state.sessionmaker, building_id=access.building.id,
            at_ts=at_ts, settings=settings, clock=clock,
        )  # fmt: skip
        # As the cycle's own notice (listeners may read the database: not in the loop).
        await run_in_threadpool(notify_plans_changed, [access.building.id])
        observe(metrics, outcome, request.app.state.sessionmaker)
        return outcome_json(outcome)

    return router
