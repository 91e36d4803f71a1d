"""Request and response models of a home's own settings: holds, away periods, prices.

Temperatures are °C on the wire. A value that only makes sense in °F (a setpoint of 69.8)
is rejected with a message saying so, rather than read as a 70 °C room.
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import AfterValidator, BaseModel, Field, field_validator

from service.api.schemas import IsoDatetime, _Strict
from service.errors import FieldError
from service.timeutil import to_epoch

SETPOINT_MIN_C, SETPOINT_MAX_C = 5.0, 35.0
FAHRENHEIT_MAX = 95.0  # up to here, a value above the °C range is a room temperature in °F
HOLD_MAX_DAYS = 7
AWAY_MAX_DAYS = 90
PRICE_MIN_USD, PRICE_MAX_USD = -1.0, 10.0  # dynamic tariffs may go negative


def celsius_setpoint(value: float) -> float:
    """A setpoint in °C within [5, 35]; an error names °F for values that look like it."""
    if not math.isfinite(value):
        raise ValueError("must be a finite number of °C")
    if SETPOINT_MAX_C < value <= FAHRENHEIT_MAX:
        celsius = (value - 32.0) * 5.0 / 9.0
        raise ValueError(
            f"{value:g} is above {SETPOINT_MAX_C:g} °C: it looks like °F ({value:g} °F = "
            f"{celsius:.1f} °C); temperatures are °C"
        )
    if not SETPOINT_MIN_C <= value <= SETPOINT_MAX_C:
        raise ValueError(f"must lie in [{SETPOINT_MIN_C:g}, {SETPOINT_MAX_C:g}] °C")
    return value


SetpointC = Annotated[float, AfterValidator(celsius_setpoint)]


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
    ts: IsoDatetime = Field(description="Start of the hour, with an offset.")
    usd_per_kwh: float = Field(ge=PRICE_MIN_USD, le=PRICE_MAX_USD, allow_inf_nan=False)

    @field_validator("ts")
    @classmethod
    def _on_the_hour(cls, value: IsoDatetime) -> IsoDatetime:
        if value.minute or value.second or value.microsecond:
            raise ValueError("must be the start of an hour")
        return value


class PricesIn(_Strict):
    hours: list[PriceHourIn] = Field(min_length=1, max_length=24 * 31)

    @field_validator("hours")
    @classmethod
    def _each_hour_once(cls, hours: list[PriceHourIn]) -> list[PriceHourIn]:
        first: dict[int, int] = {}
        for i, hour in enumerate(hours):
            j = first.setdefault(to_epoch(hour.ts), i)
            if j != i:
                raise ValueError(f"hours[{i}].ts is the same hour as hours[{j}].ts")
        return hours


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

    power_cap_kw: float | None = Field(None, gt=0, le=1000, allow_inf_nan=False)
    bh_lockout_above_c: float | None = Field(None, ge=-30, le=30, allow_inf_nan=False)
    hp_lockout_below_c: float | None = Field(None, ge=-40, le=15, allow_inf_nan=False)
    hp_min_kw: float | None = Field(None, ge=0, le=1000, allow_inf_nan=False)
    comfort_band_c: float | None = Field(None, ge=0, le=3, allow_inf_nan=False)


HOMEOWNER_SETTINGS = frozenset({"comfort_band_c"})


def settings_errors(values: dict[str, float | None], p_hp_max_kw: float) -> list[FieldError]:
    """Rules across the settings (each field's own range is checked by its model)."""
    errors = []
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
