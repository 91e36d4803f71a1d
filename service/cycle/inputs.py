"""Everything the cycle reads for one building and hour, in one short read transaction.

Only telemetry before the hour is read (``ts < at``), so a replay of a past hour sees what
the live cycle saw then. The parameters are those of the newest version learned from data
before the hour (an operator's version counts as learned before any hour).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import torch
from numpy.typing import NDArray
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from controller.resample import HOUR_S, HourlySeries
from service.cycle.readings import WINDOW_S, reading_problem, without_stuck_hours
from service.cycle.timing import PhaseTimer
from service.db.models import Building, ParamVersion, Telemetry
from service.repo.buildings import get_building
from service.repo.forecasts import ForecastWindow, forecast_window
from service.repo.home import Overrides, hourly_prices, overrides
from service.repo.plans import get_plan
from service.repo.telemetry import get_hourly, get_samples
from service.settings import Settings

PLAN_HOURS = 24
INITIAL_FIT = "initial-fit"


@dataclass(frozen=True)
class VersionState:
    """The parameter version a cycle starts from."""

    version: int
    theta_state: dict[str, float]
    theta_cost: dict[str, float] | None
    calibration_state: dict[str, Any] | None
    learned_until_ts: int | None
    identifiability: dict[str, Any] | None


@dataclass(frozen=True)
class HomeSettings:
    """A building's equipment and comfort settings (None: no such limit)."""

    power_cap_kw: float | None = None
    bh_lockout_above_c: float | None = None
    hp_lockout_below_c: float | None = None
    hp_min_kw: float | None = None
    comfort_band_c: float = 0.0

    @classmethod
    def of(cls, b: Building) -> HomeSettings:
        return cls(
            power_cap_kw=b.power_cap_kw, bh_lockout_above_c=b.bh_lockout_above_c,
            hp_lockout_below_c=b.hp_lockout_below_c, hp_min_kw=b.hp_min_kw,
            comfort_band_c=float(b.comfort_band_c or 0.0),
        )  # fmt: skip


@dataclass(frozen=True)
class CycleInputs:
    """What one cycle knows. Arrays: history (N,) hours before ``hour_ts``; plan (24,)."""

    building_id: str
    timezone: str
    calibration_mode: str
    weights: tuple[float, float, float]  # w_c $/°C/h, w_e $/kWh, w_d $/kW
    u_max_kw: tuple[float, float]
    hour_ts: int
    history: HourlySeries
    history_target_c: NDArray[np.float64]  # comfort target at the start of each history hour
    x0_c: float | None
    x0_ts: int | None
    newest_sample_ts: int | None  # of any sample before the hour
    x0_max_age_s: int
    forecast: ForecastWindow
    plan_target_c: NDArray[np.float64]  # target for the temperature at the end of each step
    version: VersionState | None
    fitted: bool  # an initial fit exists
    learned_until_ts: int | None  # the building's learning watermark
    rejections: int
    needs_calibration: bool
    previous_u_kw: NDArray[np.float64] | None  # (24, 2) last hour's MPC plan, shifted
    # Home rules (service.repo.home, controller.agent_home).
    home: HomeSettings = field(default_factory=HomeSettings)
    plan_target_source: tuple[str, ...] = ()  # per step: hold | away | schedule
    schedule_target_c: NDArray[np.float64] | None = None  # the comfort schedule alone
    plan_price_usd_per_kwh: NDArray[np.float64] | None = None  # (24,) $/kWh per step
    prices_posted: bool = False  # some step's price was posted (else the flat w_e)
    reading_problem: str | None = None  # why the indoor readings cannot be trusted

    @property
    def covered_hours(self) -> int:
        return int((~self.history.missing).sum())

    @property
    def new_hours(self) -> bool:
        """Hours before this one are not yet learned (the watermark is behind)."""
        last = self.hour_ts - HOUR_S
        return self.learned_until_ts is None or last > self.learned_until_ts


def home_problem_options(inputs: CycleInputs) -> dict[str, Any]:
    """The home's keyword arguments of :func:`controller.agent.hour_problem` (a batch of
    one): hourly price, Eq. 7 prices, comfort band, lockouts, cap, minimum modulation."""
    h = inputs.home

    def one(value: float | None, default: float) -> torch.Tensor:
        return torch.tensor([default if value is None else float(value)], dtype=torch.float64)

    price = inputs.plan_price_usd_per_kwh
    if price is None:
        price = np.full(PLAN_HOURS, inputs.weights[1])
    return {
        "price_usd_per_kwh": torch.as_tensor(price, dtype=torch.float64)[None],
        "w_c": one(inputs.weights[0], 0.2),
        "w_d": one(inputs.weights[2], 0.8),
        "band_c": one(h.comfort_band_c, 0.0),
        "hp_lockout_below_c": one(h.hp_lockout_below_c, float("nan")),
        "bh_lockout_above_c": one(h.bh_lockout_above_c, float("nan")),
        "power_cap_kw": one(h.power_cap_kw, float("inf")),
        "hp_min_kw": one(h.hp_min_kw, 0.0),
    }


def lockouts(inputs: CycleInputs) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(heat pump locked, backup locked) per step (24,), from the forecast."""
    t_out = np.asarray(inputs.forecast.t_out_c, dtype=float)
    h = inputs.home
    hp = t_out < h.hp_lockout_below_c if h.hp_lockout_below_c is not None else t_out != t_out
    bh = t_out > h.bh_lockout_above_c if h.bh_lockout_above_c is not None else t_out != t_out
    return np.asarray(hp, dtype=bool), np.asarray(bh, dtype=bool)


def comfort_targets(building: Building, hour_ts: NDArray[np.int64]) -> NDArray[np.float64]:
    """The comfort-schedule setpoint (°C) of each hour, by the building's local clock."""
    zone = ZoneInfo(building.timezone)
    schedule = building.comfort_schedule_c
    hours = [datetime.fromtimestamp(int(t), UTC).astimezone(zone).hour for t in hour_ts]
    return np.asarray([float(schedule[h]) for h in hours], dtype=np.float64)


def effective_targets(
    building: Building, ts: NDArray[np.int64], ov: Overrides
) -> tuple[NDArray[np.float64], NDArray[np.float64], tuple[str, ...]]:
    """(targets, schedule targets, sources) at ``ts``: a hold wins over an away period,
    which wins over the comfort schedule; after both end, the schedule applies again."""
    schedule = comfort_targets(building, ts)
    pairs = [ov.target_at(int(t), float(c)) for t, c in zip(ts, schedule, strict=True)]
    targets = np.asarray([p[0] for p in pairs], dtype=np.float64)
    return targets, schedule, tuple(p[1] for p in pairs)


def usable_version(session: Session, *, building_id: str, hour_ts: int) -> VersionState | None:
    """The newest version learned from data before ``hour_ts`` (operator versions first
    in line only when nothing was learned), None when there is none."""
    learned = func.coalesce(ParamVersion.learned_until_ts, -1)
    row = session.scalar(
        select(ParamVersion)
        .where(
            ParamVersion.building_id == building_id,
            (ParamVersion.learned_until_ts.is_(None)) | (ParamVersion.learned_until_ts < hour_ts),
        )
        .order_by(learned.desc(), ParamVersion.version.desc())
        .limit(1)
    )
    if row is None:
        return None
    return VersionState(
        version=row.version,
        theta_state=dict(row.theta_state),
        theta_cost=None if row.theta_cost is None else dict(row.theta_cost),
        calibration_state=row.calibration_state,
        learned_until_ts=row.learned_until_ts,
        identifiability=row.identifiability,
    )


def _previous_u(session: Session, building_id: str, hour_ts: int) -> NDArray[np.float64] | None:
    prev = get_plan(session, building_id=building_id, hour_ts=hour_ts - HOUR_S)
    if prev is None or prev.source != "mpc" or len(prev.steps) != PLAN_HOURS:
        return None
    u = np.array([[s["p_hp_kw"] or 0.0, s["p_bh_kw"] or 0.0] for s in prev.steps], dtype=float)
    return np.concatenate([u[1:], u[-1:]])  # shifted by the hour that has passed


def load_inputs(
    session: Session, *, building_id: str, hour_ts: int, settings: Settings, timer: PhaseTimer
) -> CycleInputs:
    """Read the cycle's inputs (NotFoundError for an unknown building); the forecast's
    share of the time goes to the ``forecast`` phase, the rest to ``load``."""
    b = get_building(session, building_id=building_id)
    start = hour_ts - settings.cycle_history_days * 24 * HOUR_S
    history = without_stuck_hours(
        get_hourly(session, building_id=building_id, start_ts=start, end_ts=hour_ts)
    )
    recent = get_samples(
        session, building_id=building_id, start_ts=hour_ts - settings.cycle_x0_max_age_s,
        end_ts=hour_ts,
    )  # fmt: skip
    last = recent[-1] if recent else None
    with timer.phase("forecast"):
        forecast = forecast_window(
            session, building_id=building_id, at_ts=hour_ts, hours=PLAN_HOURS
        )
    fitted = session.scalar(
        select(func.count()).where(
            ParamVersion.building_id == building_id, ParamVersion.reason == INITIAL_FIT
        )
    )
    weights = (float(b.w_c), float(b.w_e), float(b.w_d))
    ends = forecast.hour_ts + HOUR_S
    ov = overrides(
        session, building_id=building_id, start_ts=min(start, hour_ts), end_ts=int(ends[-1]) + 1
    )
    plan_target, schedule_target, target_source = effective_targets(b, ends, ov)
    history_target, _, _ = effective_targets(b, history.hour_ts, ov)
    price, posted = hourly_prices(session, building=b, start_ts=hour_ts, hours=PLAN_HOURS)
    window = get_samples(
        session, building_id=building_id, start_ts=hour_ts - WINDOW_S, end_ts=hour_ts
    )
    calibrated = (b.calibrated_w_c, b.calibrated_w_e, b.calibrated_w_d)
    inputs = CycleInputs(
        building_id=b.id,
        timezone=b.timezone,
        calibration_mode=b.calibration_mode,
        weights=weights,
        u_max_kw=(float(b.p_hp_max_kw), float(b.p_bh_max_kw)),
        hour_ts=hour_ts,
        history=history,
        history_target_c=history_target,
        x0_c=None if last is None else float(last[1]),
        x0_ts=None if last is None else int(last[0]),
        newest_sample_ts=session.scalar(
            select(func.max(Telemetry.ts)).where(
                Telemetry.building_id == building_id, Telemetry.ts < hour_ts
            )
        ),
        x0_max_age_s=settings.cycle_x0_max_age_s,
        forecast=forecast,
        plan_target_c=plan_target,
        version=usable_version(session, building_id=building_id, hour_ts=hour_ts),
        fitted=bool(fitted),
        learned_until_ts=b.learned_until_ts,
        rejections=int(b.online_rejections or 0),
        needs_calibration=bool(b.calibration_needed) or calibrated != weights,
        previous_u_kw=_previous_u(session, building_id, hour_ts),
        home=HomeSettings.of(b),
        plan_target_source=target_source,
        schedule_target_c=schedule_target,
        plan_price_usd_per_kwh=price,
        prices_posted=bool(posted.any()),
        reading_problem=reading_problem(window),
    )
    return inputs
