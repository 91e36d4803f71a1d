"""Everything the cycle reads for one building and hour, in one short read transaction.

Only telemetry before the hour is read (``ts < at``), so a replay of a past hour sees what
the live cycle saw then. The parameters are those of the newest version learned from data
before the hour (an operator's version counts as learned before any hour). A
steady-state building reads only the recent hourly rows its hour uses, any other the
whole ``cycle_history_days`` (:mod:`service.cycle.storage.window`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from functools import lru_cache
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import torch
from controller.units import HOUR_S
from numpy.typing import NDArray
from sqlalchemy.orm import Session

from controller.comfort_floor import DEFAULT_MIN_INDOOR_C
from controller.learning import RewardWeights
from controller.resample import HourlySeries
from service.core.errors import NotFoundError
from service.core.settings import Settings
from service.cycle.storage.readings import WINDOW_S, reading_problem, stuck_hours_many
from service.cycle.storage.window import (
    ambiguous_runs,
    full_history_h,
    history_starts,
    needs_calibration,
)
from service.cycle.timing import PhaseTimer
from service.db.models import Building, ParamVersion, Plan
from service.repo.buildings import get_buildings
from service.repo.forecasts import (
    PERSISTENCE_DAYS,
    ForecastWindow,
    PastWeather,
    forecast_windows,
    past_weather_of,
    persistence_span,
)
from service.repo.home import Overrides, hourly_prices_many, min_indoor_of, overrides_many
from service.repo.params import buildings_with_reason, usable_versions
from service.repo.plans import get_plans
from service.repo.telemetry import (
    Sample,
    get_hourly_many,
    get_samples_many,
    newest_sample_ts_many,
)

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


@lru_cache(maxsize=128)
def _local_hours(timezone: str, ts: bytes) -> NDArray[np.int64]:
    # A chunk's buildings share the hour grids: one conversion per zone and grid.
    zone = ZoneInfo(timezone)
    stamps = np.frombuffer(ts, dtype=np.int64).tolist()
    hours = [datetime.fromtimestamp(t, UTC).astimezone(zone).hour for t in stamps]
    return np.asarray(hours, dtype=np.int64)


def comfort_targets(building: Building, hour_ts: NDArray[np.int64]) -> NDArray[np.float64]:
    """The comfort-schedule setpoint (°C) of each hour, by the building's local clock."""
    ts = np.ascontiguousarray(hour_ts, dtype=np.int64)
    hours = _local_hours(building.timezone, ts.tobytes())
    return np.asarray(building.comfort_schedule_c, dtype=np.float64)[hours]


def effective_targets(
    building: Building, ts: NDArray[np.int64], ov: Overrides
) -> tuple[NDArray[np.float64], NDArray[np.float64], tuple[str, ...]]:
    """(targets, schedule targets, sources) at ``ts``: a hold wins over an away period,
    which wins over the comfort schedule; after both end, the schedule applies again
    (:meth:`~service.repo.home.Overrides.targets`)."""
    schedule = comfort_targets(building, ts)
    targets, sources = ov.targets(np.asarray(ts, dtype=np.int64), schedule)
    return targets, schedule, sources


def version_state(row: ParamVersion) -> VersionState:
    """The :class:`VersionState` of a stored version."""
    return VersionState(
        version=row.version,
        theta_state=dict(row.theta_state),
        theta_cost=None if row.theta_cost is None else dict(row.theta_cost),
        calibration_state=row.calibration_state,
        learned_until_ts=row.learned_until_ts,
        identifiability=row.identifiability,
    )


def usable_version(session: Session, *, building_id: str, hour_ts: int) -> VersionState | None:
    """The newest version learned from data before ``hour_ts`` (operator versions first
    in line only when nothing was learned), None when there is none."""
    row = usable_versions(session, building_ids=[building_id], hour_ts=hour_ts).get(building_id)
    return None if row is None else version_state(row)


def _previous_u(prev: Plan | None) -> NDArray[np.float64] | None:
    if prev is None or prev.source != "mpc" or len(prev.steps) != PLAN_HOURS:
        return None
    u = np.array([[s["p_hp_kw"] or 0.0, s["p_bh_kw"] or 0.0] for s in prev.steps], dtype=float)
    return np.concatenate([u[1:], u[-1:]])  # shifted by the hour that has passed


def load_inputs(
    session: Session, *, building_id: str, hour_ts: int, settings: Settings, timer: PhaseTimer
) -> CycleInputs:
    """Read the cycle's inputs (NotFoundError for an unknown building); the forecast's
    share of the time goes to the ``forecast`` phase, the rest to ``load``.
    :func:`load_inputs_many` of one building."""
    inputs, errors = load_inputs_many(
        session, building_ids=[building_id], hour_ts=hour_ts, settings=settings, timer=timer
    )
    if building_id in errors:
        raise errors[building_id]
    return inputs[building_id]


def load_inputs_many(
    session: Session,
    *,
    building_ids: Sequence[str],
    hour_ts: int,
    settings: Settings,
    timer: PhaseTimer,
) -> tuple[dict[str, CycleInputs], dict[str, Exception]]:
    """Every building's inputs for the hour, with a fixed number of statements (one per
    table, :mod:`service.repo`'s ``*_many`` readers) whatever the number of buildings.

    Returns (inputs by id, the error by id of each building whose inputs could not be
    assembled: NotFoundError for an unknown id, or a bug in its data). A statement that
    fails raises (the caller retries building by building).
    """
    ids = list(dict.fromkeys(building_ids))
    buildings = get_buildings(session, building_ids=ids)
    errors: dict[str, Exception] = {
        b: NotFoundError(f"building {b!r} does not exist") for b in ids if b not in buildings
    }
    ids = [b for b in ids if b in buildings]
    if not ids:
        return {}, errors
    # Who may need the whole history is decided before reading it (service.cycle.storage.window).
    fitted = buildings_with_reason(session, building_ids=ids, reason=INITIAL_FIT)
    starts = history_starts(buildings, ids, fitted=fitted, hour_ts=hour_ts, settings=settings)
    histories, past = _read_hourly(session, ids, starts, hour_ts, settings)
    span = max(WINDOW_S, settings.cycle.x0_max_age_s)
    samples = get_samples_many(session, building_ids=ids, start_ts=hour_ts - span, end_ts=hour_ts)
    without = [b for b in ids if not samples[b]]
    newest = (
        newest_sample_ts_many(session, building_ids=without, before_ts=hour_ts) if without else {}
    )
    with timer.phase("forecast"):
        forecasts = forecast_windows(
            session, building_ids=ids, at_ts=hour_ts, hours=PLAN_HOURS, past=past
        )
    ends = hour_ts + HOUR_S * np.arange(1, PLAN_HOURS + 1, dtype=np.int64)
    start = min(starts.values())
    ov = overrides_many(
        session, building_ids=ids, start_ts=min(start, hour_ts), end_ts=int(ends[-1]) + 1
    )
    prices = hourly_prices_many(
        session, buildings=[buildings[b] for b in ids], start_ts=hour_ts, hours=PLAN_HOURS
    )
    versions = usable_versions(session, building_ids=ids, hour_ts=hour_ts)
    previous = get_plans(session, building_ids=ids, hour_ts=hour_ts - HOUR_S)
    out: dict[str, CycleInputs] = {}
    for b in ids:
        try:
            recent = [x for x in samples[b] if x[0] >= hour_ts - settings.cycle.x0_max_age_s]
            out[b] = _assemble(
                buildings[b], hour_ts=hour_ts, settings=settings, history=histories[b],
                recent=recent, window=[x for x in samples[b] if x[0] >= hour_ts - WINDOW_S],
                newest_ts=samples[b][-1][0] if samples[b] else newest.get(b),
                forecast=forecasts[b], fitted=b in fitted, ov=ov[b], price=prices[b],
                version=versions.get(b), previous=previous.get(b),
            )  # fmt: skip
        except Exception as exc:  # isolated per building, reported by the caller
            errors[b] = exc
    return out, errors


def _read_hourly(
    session: Session,
    ids: list[str],
    starts: dict[str, int],
    hour_ts: int,
    settings: Settings,
) -> tuple[dict[str, HourlySeries], PastWeather]:
    """Each building's history from ``starts[b]`` to the hour (stuck hours marked
    missing) and the chunk's persistence weather: one statement per distinct start (one
    read of the hourly rows serves a building's history and its persistence).

    A building read from the short start whose stuck rule may depend on older hours
    (:func:`~service.cycle.storage.window.ambiguous_runs`) is read again from the full start, so
    its history is exactly the full read's newest hours.
    """
    past_lo, past_hi = persistence_span(hour_ts, PLAN_HOURS, PERSISTENCE_DAYS)
    full = hour_ts - full_history_h(settings) * HOUR_S
    needed_h = settings.cycle.online_window_h + 1
    histories: dict[str, HourlySeries] = {}
    weather: dict[str, tuple[Any, Any, Any]] = {}
    todo = dict(starts)
    while todo:
        groups: dict[int, list[str]] = {}
        for b, s in todo.items():
            groups.setdefault(s, []).append(b)
        todo = {}
        for start, group in sorted(groups.items()):
            lo = min(start, past_lo)
            dense = get_hourly_many(
                session, building_ids=group, start_ts=lo, end_ts=max(hour_ts, past_hi)
            )
            cut = _histories(dense, group, start - lo, hour_ts - start)
            again: set[str] = set()
            if start > full:
                j0, j1 = (start - lo) // HOUR_S, (hour_ts - lo) // HOUR_S
                runs = ambiguous_runs(
                    np.stack([cut[b].channel("t_in_c") for b in group]),
                    np.stack([dense[b].missing[j0:j1] for b in group]),
                    needed_h=needed_h,
                )
                again = {b for b, r in zip(group, runs.tolist(), strict=True) if r}
                todo.update((b, full) for b in again)
            k0, k1 = (past_lo - lo) // HOUR_S, (past_hi - lo) // HOUR_S
            for b in group:
                if b in again:
                    continue
                histories[b] = cut[b]
                row = dense[b]
                weather[b] = (
                    row.channel("t_out_c")[k0:k1],
                    row.channel("q_sol_wm2")[k0:k1],
                    row.missing[k0:k1],
                )
    past = past_weather_of(
        past_lo,
        np.stack([weather[b][0] for b in ids]),
        np.stack([weather[b][1] for b in ids]),
        np.stack([weather[b][2] for b in ids]),
    )
    return histories, past


def _histories(
    dense: dict[str, HourlySeries], ids: list[str], offset_s: int, span_s: int
) -> dict[str, HourlySeries]:
    """The history window of each dense series, stuck hours marked missing (vectorised
    over the buildings)."""
    k0, k1 = offset_s // HOUR_S, (offset_s + span_s) // HOUR_S
    cut = {
        b: HourlySeries(
            hour_ts=s.hour_ts[k0:k1],
            values=s.values[k0:k1],
            coverage=s.coverage[k0:k1],
            n_samples=s.n_samples[k0:k1],
            missing=s.missing[k0:k1],
            defrost=s.defrost[k0:k1],
        )
        for b, s in ((b, dense[b]) for b in ids)
    }
    series = [cut[b] for b in ids]
    stuck = stuck_hours_many(
        np.stack([s.channel("t_in_c") for s in series]),
        np.stack([s.channel("t_out_c") for s in series]),
        np.stack([s.channel("p_hp_kw") + s.channel("p_bh_kw") for s in series]),
        np.stack([s.missing for s in series]),
    )
    return {
        b: replace(cut[b], missing=cut[b].missing | stuck[k]) if stuck[k].any() else cut[b]
        for k, b in enumerate(ids)
    }


def _assemble(
    b: Building,
    *,
    hour_ts: int,
    settings: Settings,
    history: HourlySeries,
    recent: list[Sample],
    window: list[Sample],
    newest_ts: int | None,
    forecast: ForecastWindow,
    fitted: bool,
    ov: Overrides,
    price: tuple[NDArray[np.float64], NDArray[np.bool_]],
    version: ParamVersion | None,
    previous: Plan | None,
) -> CycleInputs:
    """One building's :class:`CycleInputs` from what was read for the chunk."""
    weights = (float(b.w_c), float(b.w_e), float(b.w_d))
    ends = forecast.hour_ts + HOUR_S
    plan_target, schedule_target, target_source = effective_targets(b, ends, ov)
    history_target, _, _ = effective_targets(b, history.hour_ts, ov)
    last = recent[-1] if recent else None
    return CycleInputs(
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
        newest_sample_ts=newest_ts,
        x0_max_age_s=settings.cycle.x0_max_age_s,
        forecast=forecast,
        plan_target_c=plan_target,
        version=None if version is None else version_state(version),
        fitted=fitted,
        learned_until_ts=b.learned_until_ts,
        rejections=int(b.online_rejections or 0),
        needs_calibration=needs_calibration(b),
        previous_u_kw=_previous_u(previous),
        home=HomeSettings.of(b),
        plan_target_source=target_source,
        schedule_target_c=schedule_target,
        plan_price_usd_per_kwh=price[0],
        prices_posted=bool(price[1].any()),
        reading_problem=reading_problem(window),
    )
