"""Request and response models of a home's own settings: holds, away periods, prices.

Temperatures are °C on the wire. A value that only makes sense in °F (a setpoint of 69.8)
is rejected with a message saying so, rather than read as a 70 °C room; numbers must be
JSON numbers (no strings, no booleans) and finite. The field types and hour rules are
shared with :mod:`service.api.schemas`.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import AfterValidator, BaseModel, Field

from controller.model.schedule import ComfortSchedule
from service.api.schemas import (
    BalancePointC,
    ComfortBandC,
    HourStart,
    HpLockoutC,
    HpMinKw,
    IsoDatetime,
    MinIndoorC,
    PowerCapKw,
    ScheduleIn,
    SetpointC,
    _Strict,
    distinct_hours,
    number,
)
from service.core.errors import FieldError

HOLD_MAX_DAYS = 7
AWAY_MAX_DAYS = 90
PRICE_MIN_USD, PRICE_MAX_USD = -1.0, 10.0  # dynamic tariffs may go negative


class HoldIn(_Strict):
    setpoint_c: SetpointC = Field(description="Target while the hold lasts, °C.")
    end: IsoDatetime | None = Field(
        None,
        description=(
            "When the hold ends (at most 7 days ahead). Omitted: at the next change of the "
            "comfort schedule."
        ),
    )


class HoldOut(BaseModel):
    id: int
    setpoint_c: float
    start: str
    end: str
    active: bool


class AwayIn(_Strict):
    start: IsoDatetime = Field(description="Leaving.")
    end: IsoDatetime = Field(description="Back: the house is at the comfort target by then.")
    setpoint_c: SetpointC = Field(description="Lower target while away, °C.")


class AwayOut(BaseModel):
    id: int
    start: str
    end: str
    setpoint_c: float


class PriceHourIn(_Strict):
    ts: HourStart = Field(description="Start of the hour, with an offset.")
    usd_per_kwh: float = number(ge=PRICE_MIN_USD, le=PRICE_MAX_USD)


class PricesIn(_Strict):
    hours: Annotated[list[PriceHourIn], AfterValidator(distinct_hours)] = Field(
        min_length=1, max_length=24 * 31
    )


class PriceHourOut(BaseModel):
    ts: str
    usd_per_kwh: float
    posted: bool  # False: the building's flat w_e


class PricesOut(BaseModel):
    stored: int | None = None
    hours: list[PriceHourOut]


class BuildingPatch(_Strict):
    """Settings to change; a field sent as null clears that limit (``comfort_band_c``: 0).
    Homeowners may change only :data:`HOMEOWNER_SETTINGS`."""

    power_cap_kw: PowerCapKw | None = None
    bh_lockout_above_c: BalancePointC | None = None
    hp_lockout_below_c: HpLockoutC | None = None
    hp_min_kw: HpMinKw | None = None
    comfort_band_c: ComfortBandC | None = None
    comfort_schedule_c: ScheduleIn | None = Field(
        None,
        description=(
            "Setpoint (°C) per local hour 0–23, every day; or an object of days "
            '({"weekdays": [24], "weekend": [24]}, or "mon" … "sun"). Not null.'
        ),
    )

    min_indoor_c: MinIndoorC | None = None


HOMEOWNER_SETTINGS = frozenset({"comfort_band_c", "comfort_schedule_c", "min_indoor_c"})


def lowest_setpoint_c(schedule: ScheduleIn) -> float:
    """The lowest setpoint (°C) of a schedule in its wire form, over every day."""
    s = ComfortSchedule.from_wire(schedule)
    return min(min(day) for day in (s.weekly_c or (s.hourly_c,)))


def settings_errors(
    values: dict[str, float | None],
    p_hp_max_kw: float,
    comfort_schedule_c: ScheduleIn | None = None,
) -> list[FieldError]:
    """Rules across the settings (each field's own range is checked by its model);
    ``comfort_schedule_c``: the building's schedule (its wire form), for the comfort floor."""
    errors = []
    floor = values.get("min_indoor_c")
    if floor is not None and comfort_schedule_c:
        lowest = lowest_setpoint_c(comfort_schedule_c)
        if floor > lowest:
            errors.append(
                FieldError(
                    "min_indoor_c",
                    f"must not exceed the lowest comfort-schedule setpoint ({lowest:g} °C): "
                    "the floor is a limit below the schedule, not a second schedule",
                )
            )
    cap, hp_min = values.get("power_cap_kw"), values.get("hp_min_kw")
    bal, hp_low = values.get("bh_lockout_above_c"), values.get("hp_lockout_below_c")
    if hp_min is not None and hp_min > p_hp_max_kw:
        errors.append(FieldError("hp_min_kw", f"must not exceed p_hp_max_kw ({p_hp_max_kw:g})"))
    if cap is not None and hp_min is not None and cap < hp_min:
        errors.append(FieldError("power_cap_kw", f"must be at least hp_min_kw ({hp_min:g})"))
    if bal is not None and hp_low is not None and bal <= hp_low:
        errors.append(
            FieldError(
                "bh_lockout_above_c",
                f"must be above hp_lockout_below_c ({hp_low:g}): else no heat source is "
                "allowed between them",
            )
        )
    return errors
