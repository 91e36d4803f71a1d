"""``…/forecast``: post hourly weather forecasts; read the 24-hour window the cycle uses."""

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query

from service.api.auth import POST_DATA
from service.api.deps import Access, ClockDep, SessionDep, building_access
from service.api.problem import problem_responses
from service.api.schemas import ForecastIn, ForecastStored, IsoDatetime
from service.core.timeutil import iso, to_epoch
from service.plan_events import notify_plans_changed
from service.repo.forecasts import forecast_window, store_forecast


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "forecast"])
    access_dep = Annotated[Access, Depends(building_access(POST_DATA, single=single))]

    @router.post("/forecast", response_model=ForecastStored, responses=problem_responses(400, 415))
    def post_forecast(
        body: ForecastIn, access: access_dep, session: SessionDep, clock: ClockDep
    ) -> ForecastStored:
        """Store hourly ``t_out_c`` and ``q_sol_wm2``; per hour the newest issue wins."""
        issued = to_epoch(body.issued_at) if body.issued_at else clock.now_ts()
        hours = [(to_epoch(h.ts), h.t_out_c, h.q_sol_wm2) for h in body.hours]
        stored = store_forecast(
            session, building_id=access.building.id, hours=hours, issued_ts=issued
        )
        session.commit()
        notify_plans_changed([access.building.id])  # backup heat follows the forecast
        starts = [h[0] for h in hours]
        return ForecastStored(
            stored=stored, first_hour=iso(min(starts)), last_hour=iso(max(starts)),
            issued_at=iso(issued),
        )  # fmt: skip

    @router.get("/forecast")
    def read_forecast(
        access: access_dep,
        session: SessionDep,
        clock: ClockDep,
        at: Annotated[IsoDatetime | None, Query(description="Default: now.")] = None,
    ) -> dict[str, Any]:
        """The weather for [at, at + 24 h): stored forecast, else persistence, per hour."""
        win = forecast_window(
            session, building_id=access.building.id, at_ts=to_epoch(at) if at else clock.now_ts()
        )
        return {
            "source": win.overall_source,
            "hours": [
                {
                    "ts": iso(h),
                    "t_out_c": None if t != t else t,
                    "q_sol_wm2": None if q != q else q,
                    "source": s,
                }
                for h, t, q, s in zip(
                    win.hour_ts.tolist(),
                    win.t_out_c.tolist(),
                    win.q_sol_wm2.tolist(),
                    win.source,
                    strict=True,
                )
            ],
        }

    return router
