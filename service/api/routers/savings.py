"""``…/savings``: the energy bill per local day or month against the estimated baseline
(homeowners and operators); see :mod:`service.savings` and :mod:`controller.savings`."""

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query

from service.api.auth import PRICE
from service.api.deps import Access, ClockDep, SessionDep, building_access
from service.api.problem import ProblemError, problem_responses
from service.api.savings_schemas import SavingsReport
from service.api.schemas import IsoDatetime
from service.core.errors import FieldError, InvalidError
from service.core.timeutil import to_epoch
from service.savings import SavingsUnavailableError, savings_report

DAY_S = 86_400
#: The longest window a report covers, days (a year of days, two years of months).
MAX_DAYS = {"day": 400, "month": 800}
#: The window when ``from`` is omitted, days before ``to``.
DEFAULT_DAYS = {"day": 31, "month": 365}


def make_router(*, single: bool) -> APIRouter:
    router = APIRouter(tags=["short paths" if single else "savings"])
    access_dep = Annotated[Access, Depends(building_access(PRICE, single=single))]

    @router.get("/savings", response_model=SavingsReport, responses=problem_responses(400, 409))
    def read_savings(
        access: access_dep,
        session: SessionDep,
        clock: ClockDep,
        start: Annotated[
            IsoDatetime | None,
            Query(alias="from", description="Default: 31 days (period=day) or a year before to."),
        ] = None,
        end: Annotated[IsoDatetime | None, Query(alias="to", description="Default: now.")] = None,
        period: Annotated[Literal["day", "month"], Query(description="Local calendar periods.")] = (
            "day"
        ),
    ) -> dict[str, Any]:
        """The bill (energy at the hourly prices, plus the demand charge where ``w_d`` > 0),
        energy, backup energy and discomfort per local day or month, and for the periods
        since bldgctl took over the same for the baseline — the previous controller, a
        reactive thermostat on the comfort targets, on the same weather, estimated by the
        learned model calibrated to the metered data (IPMVP Option D) — with the savings and
        a 90 % band. Earlier periods are ``baseline_history``: metered, no savings."""
        now = clock.now_ts()
        end_ts = min(to_epoch(end), now) if end is not None else now
        start_ts = to_epoch(start) if start is not None else end_ts - DEFAULT_DAYS[period] * DAY_S
        if start_ts >= end_ts:
            raise InvalidError(
                "empty window", [FieldError("from", "must be before to (and before now)")]
            )
        if end_ts - start_ts > MAX_DAYS[period] * DAY_S:
            raise InvalidError(
                "window too long",
                [FieldError("from", f"at most {MAX_DAYS[period]} days before to for {period}")],
            )
        try:
            return savings_report(session, access.building, start_ts, end_ts, period)
        except SavingsUnavailableError as exc:
            raise ProblemError(409, str(exc), slug="no-model") from None

    return router
