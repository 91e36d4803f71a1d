"""``…/discomfort-price``: the homeowner's one number, w_c in $/°C/h."""

from typing import Annotated

from fastapi import APIRouter, Depends

from service.api.auth import PRICE
from service.api.deps import Access, SessionDep, building_access
from service.api.problem import problem_responses
from service.api.schemas import DiscomfortPrice, DiscomfortPriceOut
from service.plan_events import notify_plans_changed
from service.repo.buildings import set_discomfort_price


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "discomfort price"])
    access_dep = Annotated[Access, Depends(building_access(PRICE, single=single))]

    def _out(access: Access) -> DiscomfortPriceOut:
        b = access.building
        return DiscomfortPriceOut(
            w_c_usd_per_degc_h=b.w_c,
            calibration_mode=b.calibration_mode,
            calibration_needed=bool(b.calibration_needed),
        )

    @router.get("/discomfort-price", response_model=DiscomfortPriceOut)
    def read_price(access: access_dep) -> DiscomfortPriceOut:
        """The current price of discomfort."""
        return _out(access)

    @router.put(
        "/discomfort-price",
        response_model=DiscomfortPriceOut,
        responses=problem_responses(400, 415),
    )
    def set_price(
        body: DiscomfortPrice, access: access_dep, session: SessionDep
    ) -> DiscomfortPriceOut:
        """Set w_c in (0, 100]; a change is audited and flags recalibration for the cycle."""
        set_discomfort_price(
            session,
            building_id=access.building.id,
            w_c=body.w_c_usd_per_degc_h,
            actor=access.principal.key_id,
        )
        session.commit()
        notify_plans_changed([access.building.id])
        return _out(access)

    return router
