"""``/v1/buildings``: create, list and read buildings (operators); change their equipment
and comfort settings (PATCH: operators, and homeowners for the comfort band and the
comfort schedule)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response

from controller.agent.comfort_floor import DEFAULT_MIN_INDOOR_C
from service.api.auth import OPERATOR_ONLY, PRICE, Principal
from service.api.deps import (
    Access,
    ClockDep,
    SessionDep,
    building_access,
    role_access,
)
from service.api.home_schemas import (
    HOMEOWNER_SETTINGS,
    BuildingPatch,
    lowest_setpoint_c,
    settings_errors,
)
from service.api.paging import (
    BuildingAfter,
    BuildingLimit,
    buildings_page,
    link_next,
    relative_url,
)
from service.api.problem import ProblemError, problem_responses
from service.api.schemas import BuildingCreate, BuildingOut
from service.core.errors import FieldError, InvalidError
from service.plan_events import notify_plans_changed
from service.repo.buildings import create_building, update_schedule
from service.repo.home import SETTING_COLUMNS, update_settings
from service.repo.params import add_param_version, check_theta_state

router = APIRouter(prefix="/v1/buildings", tags=["buildings"])
OperatorDep = Annotated[Principal, Depends(role_access(OPERATOR_ONLY))]


@router.post(
    "", status_code=201, response_model=BuildingOut, responses=problem_responses(400, 415, 409)
)
def create(
    body: BuildingCreate, principal: OperatorDep, session: SessionDep, response: Response
) -> BuildingOut:
    """Create a building; an initial θ_state must lie within the physical bounds."""
    if principal.building_id is not None:
        raise ProblemError(403, "only an operator key without a building may create buildings")
    if body.theta_state is not None:
        errors = check_theta_state(body.theta_state.model_dump(), prefix="theta_state.")
        if errors:
            raise InvalidError("physically implausible theta_state", errors)
    settings = {n: getattr(body, n) for n in SETTING_COLUMNS}
    if "min_indoor_c" not in body.model_fields_set:  # the default never exceeds the schedule
        settings["min_indoor_c"] = min(
            DEFAULT_MIN_INDOOR_C, lowest_setpoint_c(body.comfort_schedule_c)
        )
    errors = settings_errors(settings, body.p_hp_max_kw, body.comfort_schedule_c)
    if errors:
        raise InvalidError("inconsistent equipment settings", errors)
    building = create_building(
        session, building_id=body.id, name=body.name, timezone=body.timezone,
        p_hp_max_kw=body.p_hp_max_kw, p_bh_max_kw=body.p_bh_max_kw,
        comfort_schedule_c=body.comfort_schedule_c,
        calibration_mode=body.calibration_mode,
        w_c=body.w_c_usd_per_degc_h, w_e=body.w_e_usd_per_kwh, w_d=body.w_d_usd_per_kw,
        latitude=body.latitude, longitude=body.longitude,
        forecast_provider=body.forecast_provider,
    )  # fmt: skip
    for name, value in settings.items():
        setattr(building, name, value)
    if body.theta_state is not None:
        add_param_version(
            session,
            building_id=building.id,
            theta_state=body.theta_state.model_dump(),
            theta_cost=None if body.theta_cost is None else body.theta_cost.model_dump(),
            reason=f"initial, set by operator key {principal.key_id}",
        )
    session.commit()
    notify_plans_changed([building.id])  # the short paths' only building may change
    response.headers["Location"] = f"/v1/buildings/{building.id}"
    return BuildingOut.of(building)


@router.get("", response_model=list[BuildingOut])
def list_all(
    request: Request,
    response: Response,
    principal: OperatorDep,
    session: SessionDep,
    limit: BuildingLimit = 100,
    after: BuildingAfter = None,
) -> list[BuildingOut]:
    """The buildings the operator key may see, by id, paged: a ``Link: <…>; rel="next"``
    header (relative) names the next page."""
    only = None if principal.building_id is None else [principal.building_id]
    rows, cursor = buildings_page(session, only_ids=only, after_id=after, limit=limit)
    link_next(response, None if cursor is None else relative_url(request, after=cursor))
    return [BuildingOut.of(b) for b in rows]


@router.patch("/{building_id}", response_model=BuildingOut, responses=problem_responses(400, 415))
def patch(
    body: BuildingPatch,
    access: Annotated[Access, Depends(building_access(PRICE, single=False))],
    session: SessionDep,
    clock: ClockDep,
) -> BuildingOut:
    """Change equipment and comfort settings (operators: all; homeowners: the comfort
    band and the comfort schedule). Every change is audited; a field sent as null clears
    that limit (the schedule cannot be null)."""
    b = access.building
    sent = {n: getattr(body, n) for n in body.model_fields_set}
    if access.principal.role != "operator":
        denied = sorted(set(sent) - HOMEOWNER_SETTINGS)
        if denied:
            raise ProblemError(
                403, f"a {access.principal.role} key may change only "
                f"{', '.join(sorted(HOMEOWNER_SETTINGS))}; not {', '.join(denied)}",
                slug="forbidden",
            )  # fmt: skip
    if "comfort_band_c" in sent and sent["comfort_band_c"] is None:
        sent["comfort_band_c"] = 0.0
    schedule = sent.pop("comfort_schedule_c", None)
    if "comfort_schedule_c" in body.model_fields_set and schedule is None:
        raise InvalidError(
            "invalid comfort schedule",
            [FieldError("comfort_schedule_c", "must be a schedule, not null")],
        )
    if "min_indoor_c" in sent and sent["min_indoor_c"] is None:
        sent["min_indoor_c"] = DEFAULT_MIN_INDOOR_C
    merged = {n: getattr(b, n) for n in SETTING_COLUMNS} | sent
    errors = settings_errors(
        merged, float(b.p_hp_max_kw), schedule if schedule is not None else b.comfort_schedule_c
    )
    if errors:
        raise InvalidError("inconsistent equipment settings", errors)
    update_settings(
        session, building=b, changes=sent, actor=access.principal.key_id, now_ts=clock.now_ts()
    )
    if schedule is not None:
        update_schedule(
            session, building=b, schedule_c=schedule,
            actor=access.principal.key_id, now_ts=clock.now_ts(),
        )  # fmt: skip
    session.commit()
    notify_plans_changed([b.id])
    return BuildingOut.of(b)


@router.get("/{building_id}", response_model=BuildingOut)
def read(
    access: Annotated[Access, Depends(building_access(OPERATOR_ONLY, single=False))],
) -> BuildingOut:
    """One building."""
    return BuildingOut.of(access.building)
