"""What one cycle knows for one building and hour (:class:`CycleInputs`): shared by the
cycle's storage, which reads it (:mod:`service.cycle.storage.inputs`), and its planning,
which computes on it (:mod:`service.cycle.planning`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray

from controller.agent.comfort_floor import DEFAULT_MIN_INDOOR_C
from controller.learning import RewardWeights
from controller.resample import HourlySeries
from controller.units import HOUR_S
from service.repo.forecasts import ForecastWindow
from service.repo.home import min_indoor_of

if TYPE_CHECKING:
    from service.db.models import Building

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
    # losses["model"]: the structure, why it was chosen, the latest state estimate.
    model: dict[str, Any] | None = None


@dataclass(frozen=True)
class HomeSettings:
    """A building's equipment and comfort settings (None: no such limit)."""

    power_cap_kw: float | None = None
    bh_lockout_above_c: float | None = None
    hp_lockout_below_c: float | None = None
    hp_min_kw: float | None = None
    comfort_band_c: float = 0.0
    min_indoor_c: float = DEFAULT_MIN_INDOOR_C  # comfort floor, °C

    @classmethod
    def of(cls, b: Building) -> HomeSettings:
        return cls(
            power_cap_kw=b.power_cap_kw, bh_lockout_above_c=b.bh_lockout_above_c,
            hp_lockout_below_c=b.hp_lockout_below_c, hp_min_kw=b.hp_min_kw,
            comfort_band_c=float(b.comfort_band_c or 0.0), min_indoor_c=min_indoor_of(b),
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
    # Home rules (service.repo.home, controller.agent.problem).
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


def reward_weights_of(inputs: CycleInputs) -> RewardWeights:
    """The Eq. 7 prices θ_cost is calibrated against: the building's w_c and w_d, and as
    w_e the mean of the plan window's posted hourly prices where some were posted (the
    prices actually in force; their shape enters each plan through κ), else its flat w_e."""
    w_c, w_e, w_d = inputs.weights
    price = inputs.plan_price_usd_per_kwh
    if inputs.prices_posted and price is not None and len(price):
        w_e = max(float(np.mean(price)), 0.0)  # Eq. 7's w_e is ≥ 0; negative hours average in
    return RewardWeights(w_c, w_e, w_d)


def home_problem_options(inputs: CycleInputs) -> dict[str, Any]:
    """The home's keyword arguments of :func:`controller.agent.hourly.hour_problem` (a batch of
    one): hourly price, Eq. 7 prices, comfort band, lockouts, cap, minimum modulation,
    away steps."""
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
        "min_indoor_c": one(h.min_indoor_c, DEFAULT_MIN_INDOOR_C),
        "hp_lockout_below_c": one(h.hp_lockout_below_c, float("nan")),
        "bh_lockout_above_c": one(h.bh_lockout_above_c, float("nan")),
        "power_cap_kw": one(h.power_cap_kw, float("inf")),
        "hp_min_kw": one(h.hp_min_kw, 0.0),
        # Away steps get one-sided discomfort: the plan pre-heats for the return.
        "away_steps": torch.tensor([[src == "away" for src in inputs.plan_target_source]])
        if len(inputs.plan_target_source) == PLAN_HOURS
        else None,
    }


def lockouts(inputs: CycleInputs) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(heat pump locked, backup locked) per step (24,), from the forecast."""
    t_out = np.asarray(inputs.forecast.t_out_c, dtype=float)
    h = inputs.home
    hp = t_out < h.hp_lockout_below_c if h.hp_lockout_below_c is not None else t_out != t_out
    bh = t_out > h.bh_lockout_above_c if h.bh_lockout_above_c is not None else t_out != t_out
    return np.asarray(hp, dtype=bool), np.asarray(bh, dtype=bool)
