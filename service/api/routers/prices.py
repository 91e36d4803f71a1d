"""``…/prices``: hourly electricity prices (time-of-use or dynamic tariff), $/kWh."""

from typing import Annotated

from fastapi import APIRouter, Depends, Query

from controller.units import HOUR_S
from service.api.auth import READ_ACTION
from service.api.deps import Access, ClockDep, SessionDep, building_access
from service.api.home_schemas import PriceHourOut, PricesIn, PricesOut
from service.api.problem import problem_responses
from service.api.schemas import IsoDatetime
from service.core.timeutil import iso, to_epoch
from service.plan_events import notify_plans_changed
from service.repo.home import hourly_prices, store_prices


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "prices"])
    access_dep = Annotated[Access, Depends(building_access(READ_ACTION, single=single))]

    def _window(access: Access, session: SessionDep, start: int, hours: int) -> list[PriceHourOut]:
        price, posted = hourly_prices(session, building=access.building, start_ts=start,
                                      hours=hours)  # fmt: skip
        return [
            PriceHourOut(ts=iso(start + k * HOUR_S), usd_per_kwh=float(p), posted=bool(q))
            for k, (p, q) in enumerate(zip(price, posted, strict=True))
        ]

    @router.get("/prices", response_model=PricesOut)
    def read_prices(
        access: access_dep, session: SessionDep, clock: ClockDep,
        start: Annotated[IsoDatetime | None, Query(description="Default: this hour.")] = None,
        hours: Annotated[int, Query(ge=1, le=24 * 31)] = 24,
    ) -> PricesOut:  # fmt: skip
        """The price of each hour from ``start``; hours without a posted price show w_e."""
        at = to_epoch(start) if start else clock.now_ts()
        return PricesOut(hours=_window(access, session, at // HOUR_S * HOUR_S, hours))

    @router.post("/prices", response_model=PricesOut, responses=problem_responses(400, 415))
    def post_prices(
        body: PricesIn, access: access_dep, session: SessionDep, clock: ClockDep
    ) -> PricesOut:
        """Store hourly prices ($/kWh, −1…10); a later post of an hour replaces it. Eq. 7,
        the MPC's tariff term and the explanation use them from the next cycle on. The
        answer lists the hours stored (in order), not the span between them."""
        rows = [(to_epoch(h.ts), h.usd_per_kwh) for h in body.hours]
        n = store_prices(
            session, building_id=access.building.id, prices=rows,
            actor=access.principal.key_id, now_ts=clock.now_ts(),
        )  # fmt: skip
        session.commit()
        notify_plans_changed([access.building.id])
        # What was stored, in order: never the span between (two hours a year apart).
        stored = [PriceHourOut(ts=iso(ts), usd_per_kwh=p, posted=True) for ts, p in sorted(rows)]
        return PricesOut(stored=n, hours=stored)

    return router
