"""Request and response models of the small JSON endpoints (telemetry is parsed by hand)."""

from __future__ import annotations

import re
from datetime import datetime
from functools import lru_cache
from typing import TYPE_CHECKING, Annotated, Any, Literal, Protocol, TypeVar
from zoneinfo import available_timezones

from pydantic import (
    AfterValidator,
    AwareDatetime,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    ValidatorFunctionWrapHandler,
    WithJsonSchema,
    WrapValidator,
    field_validator,
    model_validator,
)

from controller.model.schedule import DAY_GROUPS, WEEKDAYS, ComfortSchedule, ScheduleError
from service.api.deps import BUILDING_ID_PATTERN
from service.core.timeutil import in_range, iso, to_epoch
from service.core.units import OUTDOOR, SETPOINT, TemperatureKind, celsius_problem
from service.db.models import Building
from service.repo.buildings import default_comfort_schedule
from service.repo.home import min_indoor_of

_ISO_DATE = re.compile(r"\d{4}-\d\d-\d\d[Tt ]")


def _iso_string(value: Any) -> Any:
    # Pydantic's lax mode reads numbers (and digit strings) as epoch seconds or
    # milliseconds; the API documents ISO 8601 strings, so nothing else gets through.
    if isinstance(value, datetime) or (isinstance(value, str) and _ISO_DATE.match(value)):
        return value
    raise ValueError("must be an ISO 8601 timestamp with a UTC offset, e.g. 2024-01-15T06:00:00Z")


def _within_range(value: datetime) -> datetime:
    if not in_range(to_epoch(value)):
        raise ValueError("must lie between 1970-01-01 and 2100-01-01 (UTC)")
    return value


#: An aware datetime given as an ISO 8601 string (JSON body or query parameter), within
#: the years the API accepts (:data:`service.core.timeutil.LATEST_TS`).
IsoDatetime = Annotated[AwareDatetime, BeforeValidator(_iso_string), AfterValidator(_within_range)]


def _start_of_hour(value: datetime) -> datetime:
    if value.minute or value.second or value.microsecond:
        raise ValueError("must be the start of an hour")
    return value


#: The start of an hour, as :data:`IsoDatetime`.
HourStart = Annotated[IsoDatetime, AfterValidator(_start_of_hour)]


class _Hourly(Protocol):
    ts: datetime


HourT = TypeVar("HourT", bound=_Hourly)


def distinct_hours(hours: list[HourT]) -> list[HourT]:
    """``hours`` unchanged, or ValueError naming two items for the same hour: two values
    for one hour contradict each other, so neither is stored."""
    first: dict[int, int] = {}
    for i, hour in enumerate(hours):
        j = first.setdefault(to_epoch(hour.ts), i)
        if j != i:
            raise ValueError(f"hours[{i}].ts is the same hour as hours[{j}].ts")
    return hours


def number(**rules: Any) -> Any:
    """A JSON number field: strict (a string such as "21", or true, is refused rather than
    read as a number) and finite, with the given bounds (``ge``, ``gt``, ``le``, …)."""
    return Field(allow_inf_nan=False, strict=True, **rules)


def _celsius(kind: TemperatureKind, action: str) -> AfterValidator:
    def check(value: float) -> float:
        problem = celsius_problem(value, kind, action)
        if problem is not None:
            raise ValueError(problem)
        return value

    return AfterValidator(check)


Finite = Annotated[float, number()]
#: A setpoint in °C within [5, 35]; a value that looks like °F is named so.
SetpointC = Annotated[float, number(), _celsius(SETPOINT, "temperatures are °C")]
#: An outdoor temperature in °C within [−60, 50]; a value that looks like °F is named so.
OutdoorC = Annotated[float, number(), _celsius(OUTDOOR, "temperatures are °C")]
# The home's equipment and comfort settings (HomeSettingsFields, BuildingPatch).
PowerCapKw = Annotated[float, number(gt=0, le=1000)]
BalancePointC = Annotated[float, number(ge=-30, le=30)]
HpLockoutC = Annotated[float, number(ge=-40, le=15)]
HpMinKw = Annotated[float, number(ge=0, le=1000)]
ComfortBandC = Annotated[float, number(ge=0, le=3)]
MinIndoorC = Annotated[float, number(ge=5, le=22)]


@lru_cache(maxsize=1)
def _zones() -> frozenset[str]:
    return frozenset(available_timezones())


class _Strict(BaseModel):
    """Request bodies: no unknown fields, and numbers must be JSON numbers (:func:`number`,
    strict on each): lax mode would read "0.5" and true as numbers."""

    model_config = ConfigDict(extra="forbid")


#: One day of the comfort schedule: a setpoint (°C) per local hour 0–23.
DaySchedule = Annotated[list[SetpointC], Field(min_length=24, max_length=24)]


def _schedule(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
    # A list is one day (its errors keep their index, comfort_schedule_c[23]); an object
    # is checked here, so an error names the field and the day rather than the branches
    # of a pydantic union, and every value gets the °F check of SetpointC.
    if not isinstance(value, dict):
        return ComfortSchedule(tuple(handler(value))).to_wire()
    for day, values in value.items():
        if not isinstance(values, list):
            continue  # the shape is checked by from_wire
        for h, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise ValueError(f"{day}[{h}]: must be a number (°C)")
            problem = celsius_problem(float(v), SETPOINT, "temperatures are °C")
            if problem is not None:
                raise ValueError(f"{day}[{h}]: {problem}")
    try:
        return ComfortSchedule.from_wire(value).to_wire()
    except ScheduleError as exc:
        raise ValueError(str(exc).removeprefix("schedule: ").replace("schedule.", "")) from None


_DAY_SCHEMA = {"type": "array", "items": {"type": "number"}, "minItems": 24, "maxItems": 24}
if TYPE_CHECKING:
    ScheduleIn = list[float] | dict[str, list[float]]
else:
    #: A comfort schedule on the wire, validated to its stored form
    #: (:meth:`controller.model.schedule.ComfortSchedule.to_wire`): 24 setpoints (°C, local
    #: hours 0–23, every day), or an object of days by name (``"mon"`` … ``"sun"``) or
    #: group (``"weekdays"``: Monday–Friday, ``"weekend"``); a day's own key wins over its
    #: group's, and every day must be covered.
    ScheduleIn = Annotated[
        DaySchedule,
        WrapValidator(_schedule),
        WithJsonSchema(
            {
                "anyOf": [
                    _DAY_SCHEMA,
                    {
                        "type": "object",
                        "properties": {k: _DAY_SCHEMA for k in (*DAY_GROUPS, *WEEKDAYS)},
                        "additionalProperties": False,
                    },
                ]
            }
        ),
    ]


class ThetaStateIn(_Strict):
    """θ_state (units: kWh/°C, °C/kW, °C/kW, °C, 1, m²); checked against ParamBounds."""

    C: Finite
    R_m: Finite
    R_out: Finite
    T_m: Finite
    eta: Finite
    alpha: Finite


class ThetaCostIn(_Strict):
    O: Annotated[float, number(gt=0)]  # noqa: E741 (the paper's name)
    R1: Annotated[float, number(gt=0)]
    R2: Annotated[float, number(gt=0)]


class HomeSettingsFields(_Strict):
    """Equipment and comfort settings of a building (None: no such limit)."""

    power_cap_kw: PowerCapKw | None = Field(
        None,
        description="Household cap on heat pump + backup power, kW; every planned hour obeys it.",
    )
    bh_lockout_above_c: BalancePointC | None = Field(
        None, description="Balance point: no backup heat when it is warmer outside than this, °C."
    )
    hp_lockout_below_c: HpLockoutC | None = Field(
        None, description="Heat pump minimum operating outdoor temperature, °C."
    )
    hp_min_kw: HpMinKw | None = Field(
        None, description="Minimum heat-pump modulation, kW: smaller commands become 0 or this."
    )
    comfort_band_c: ComfortBandC = Field(
        0.0, description="Half-width of the band around the target with no discomfort, °C."
    )
    min_indoor_c: MinIndoorC = Field(
        16.0,
        description="Comfort floor, °C (5–22): no plan predicts the house below it, backup "
        "heat is allowed whenever it is or is predicted to be below it, and no fallback "
        "setpoint is lower. At most the lowest comfort-schedule setpoint; omitted, 16 °C "
        "or that setpoint if lower.",
    )


class BuildingCreate(HomeSettingsFields):
    id: str = Field(pattern=BUILDING_ID_PATTERN, examples=["house-1"])
    name: str = Field(min_length=1, max_length=200)
    timezone: str = Field(description="IANA time zone, e.g. Europe/Berlin.")
    p_hp_max_kw: float = number(gt=0, le=1000)
    p_bh_max_kw: float = number(ge=0, le=1000)
    comfort_schedule_c: ScheduleIn = Field(
        default_factory=default_comfort_schedule,
        description=(
            "Setpoint (°C) per local hour 0–23, every day; or an object of days "
            '({"weekdays": [24], "weekend": [24]}, or "mon" … "sun"). Default 21 °C '
            "06–22 h, else 18 °C."
        ),
    )
    calibration_mode: Literal["online", "initial"] = "online"
    w_c_usd_per_degc_h: float = number(default=0.2, gt=0, le=100)
    w_e_usd_per_kwh: float = number(default=0.15, ge=0, le=100)
    w_d_usd_per_kw: float = number(default=0.8, ge=0, le=100)
    theta_state: ThetaStateIn | None = None
    theta_cost: ThetaCostIn | None = None
    latitude: float | None = number(default=None, ge=-90, le=90)
    longitude: float | None = number(default=None, ge=-180, le=180)
    forecast_provider: Literal["open-meteo"] | None = None

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, value: str) -> str:
        if value not in _zones():
            raise ValueError("must be an IANA time zone name such as Europe/Berlin")
        return value

    @model_validator(mode="after")
    def _provider_needs_location(self) -> BuildingCreate:
        if self.forecast_provider and (self.latitude is None or self.longitude is None):
            raise ValueError("forecast_provider needs latitude and longitude")
        return self


class BuildingOut(BaseModel):
    id: str
    name: str
    timezone: str
    p_hp_max_kw: float
    p_bh_max_kw: float
    comfort_schedule_c: list[float] | dict[str, list[float]]
    calibration_mode: str
    w_c_usd_per_degc_h: float
    w_e_usd_per_kwh: float
    w_d_usd_per_kw: float
    latitude: float | None
    longitude: float | None
    forecast_provider: str | None
    created_at: str
    updated_at: str
    learned_until: str | None
    calibration_needed: bool
    power_cap_kw: float | None = None
    bh_lockout_above_c: float | None = None
    hp_lockout_below_c: float | None = None
    hp_min_kw: float | None = None
    comfort_band_c: float = 0.0
    min_indoor_c: float = 16.0

    @classmethod
    def of(cls, b: Building) -> BuildingOut:
        return cls(
            id=b.id, name=b.name, timezone=b.timezone, p_hp_max_kw=b.p_hp_max_kw,
            p_bh_max_kw=b.p_bh_max_kw, comfort_schedule_c=b.comfort_schedule_c,
            calibration_mode=b.calibration_mode, w_c_usd_per_degc_h=b.w_c,
            w_e_usd_per_kwh=b.w_e, w_d_usd_per_kw=b.w_d, latitude=b.latitude,
            longitude=b.longitude, forecast_provider=b.forecast_provider,
            created_at=iso(b.created_ts), updated_at=iso(b.updated_ts),
            learned_until=None if b.learned_until_ts is None else iso(b.learned_until_ts),
            calibration_needed=bool(b.calibration_needed), power_cap_kw=b.power_cap_kw,
            bh_lockout_above_c=b.bh_lockout_above_c, hp_lockout_below_c=b.hp_lockout_below_c,
            hp_min_kw=b.hp_min_kw, comfort_band_c=float(b.comfort_band_c or 0.0),
            min_indoor_c=min_indoor_of(b),
        )  # fmt: skip


class DiscomfortPrice(_Strict):
    w_c_usd_per_degc_h: float = number(gt=0, le=100, description="Price of discomfort, $/°C/h.")


class DiscomfortPriceOut(BaseModel):
    w_c_usd_per_degc_h: float
    calibration_mode: str
    calibration_needed: bool


class ForecastHourIn(_Strict):
    ts: HourStart = Field(description="Start of the hour, with an offset.")
    t_out_c: OutdoorC
    q_sol_wm2: float = number(ge=0, le=1500)


class ForecastIn(_Strict):
    issued_at: IsoDatetime | None = Field(
        None, description="When the forecast was issued (default: now); newest issue wins."
    )
    hours: Annotated[list[ForecastHourIn], AfterValidator(distinct_hours)] = Field(
        min_length=1, max_length=24 * 16
    )


class ForecastStored(BaseModel):
    stored: int
    first_hour: str
    last_hour: str
    issued_at: str
