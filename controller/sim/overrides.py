r"""A home's target overrides (holds, away periods) and equipment limits, for simulation.

Derivations and details: docs/simulation.md, "Overrides and equipment limits in simulation".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from controller.model.schedule import ComfortSchedule
from controller.sim.closed_loop import ClosedLoopResult

FloatArray = NDArray[np.float64]
_EPS_H = 1e-9  # the simulation clock is a float sum of 5-minute steps


@dataclass(frozen=True)
class Override:
    """A target ``target_c`` (°C) over clock hours ``[start_h, end_h)``."""

    start_h: float
    end_h: float
    target_c: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.start_h) and math.isfinite(self.end_h)):
            raise ValueError("override: start and end must be finite")
        if not self.start_h < self.end_h:
            raise ValueError(
                f"override: start {self.start_h:g} h must be before end {self.end_h:g} h"
            )
        if not 5.0 <= self.target_c <= 35.0:
            raise ValueError(f"override: target must lie in [5, 35] °C, got {self.target_c:g}")

    def covers(self, t_h: FloatArray) -> NDArray[np.bool_]:
        """Whether each time lies in ``[start_h, end_h)``."""
        return (t_h + _EPS_H >= self.start_h) & (t_h + _EPS_H < self.end_h)


def effective_target(
    t_h: ArrayLike,
    schedule_c: ArrayLike,
    holds: Sequence[Override] = (),
    away: Sequence[Override] = (),
) -> FloatArray:
    """Targets (°C) at clock times ``t_h``: hold, else away, else schedule.

    Parameters
    ----------
    t_h:
        Clock times, hours (any shape).
    schedule_c:
        The comfort schedule's target at ``t_h``, °C (same shape).
    holds, away:
        The holds and away periods.
    """
    t = np.asarray(t_h, dtype=np.float64)
    out = np.broadcast_to(np.asarray(schedule_c, dtype=np.float64), t.shape).copy()
    # Apply in reverse priority so that the first hold listed wins, as in the service.
    for item in (*reversed(away), *reversed(holds)):
        out = np.where(item.covers(t), item.target_c, out)
    return out


def override_source(
    t_h: ArrayLike, holds: Sequence[Override] = (), away: Sequence[Override] = ()
) -> NDArray[np.str_]:
    """``"hold"``, ``"away"`` or ``"schedule"`` at each time, by the same rule."""
    t = np.asarray(t_h, dtype=np.float64)
    out = np.full(t.shape, "schedule", dtype="<U8")
    for item in away:
        out = np.where(item.covers(t), "away", out)
    for item in holds:
        out = np.where(item.covers(t), "hold", out)
    return out


@dataclass(frozen=True)
class OverrideSchedule(ComfortSchedule):
    """A comfort schedule with holds and away periods on top (docs/simulation.md)."""

    holds: tuple[Override, ...] = ()
    away: tuple[Override, ...] = ()

    @classmethod
    def wrap(
        cls,
        schedule: ComfortSchedule,
        holds: Sequence[Override] = (),
        away: Sequence[Override] = (),
    ) -> OverrideSchedule:
        """``schedule`` with the overrides applied."""
        return cls(schedule.hourly_c, schedule.weekly_c, holds=tuple(holds), away=tuple(away))

    def schedule_at_hours(self, t_h: ArrayLike) -> FloatArray:
        """The comfort schedule alone (no overrides), °C."""
        return ComfortSchedule.at_hours(self, t_h)

    def at_hours(self, t_h: ArrayLike) -> FloatArray:
        """The effective target (°C) at clock times ``t_h``, any shape."""
        return effective_target(t_h, self.schedule_at_hours(t_h), self.holds, self.away)

    def away_at_hours(self, t_h: ArrayLike) -> NDArray[np.bool_]:
        """Whether the effective target at each time is an away period's (no hold)."""
        return override_source(t_h, self.holds, self.away) == "away"


def away_steps(schedule: ComfortSchedule, t0_h: float, hours: int) -> NDArray[np.bool_]:
    """(hours,) whether each hourly step from clock time ``t0_h`` *ends* in an away period
    (the plan's targets are those at the end of a step; all False without overrides).
    Those steps get one-sided discomfort in the plan (:mod:`controller.solver.one_sided`)."""
    ends = t0_h + np.arange(1, hours + 1, dtype=np.float64)
    if isinstance(schedule, OverrideSchedule):
        return schedule.away_at_hours(ends)
    return np.zeros(hours, dtype=bool)


@dataclass(frozen=True)
class Equipment:
    """One home's equipment limits (defaults: none).

    Attributes
    ----------
    power_cap_kw:
        Cap on P_HP + P_BH, kW (inf: none).
    hp_lockout_below_c:
        Heat pump off below this outdoor temperature, °C (NaN: none).
    bh_lockout_above_c:
        Backup heat off above this outdoor temperature (balance point), °C (NaN: none).
    hp_min_kw:
        Minimum heat-pump modulation: a running heat pump draws at least this, kW (0: none).
    """

    power_cap_kw: float = math.inf
    hp_lockout_below_c: float = math.nan
    bh_lockout_above_c: float = math.nan
    hp_min_kw: float = 0.0

    @property
    def active(self) -> bool:
        """Any limit set."""
        return (
            math.isfinite(self.power_cap_kw)
            or not math.isnan(self.hp_lockout_below_c)
            or not math.isnan(self.bh_lockout_above_c)
            or self.hp_min_kw > 0
        )

    def hour_problem_options(self, batch: int) -> dict[str, torch.Tensor]:
        """Keyword arguments of :func:`controller.agent.hourly.hour_problem`, each (batch,)."""
        values = {
            "power_cap_kw": self.power_cap_kw,
            "hp_lockout_below_c": self.hp_lockout_below_c,
            "bh_lockout_above_c": self.bh_lockout_above_c,
            "hp_min_kw": self.hp_min_kw,
        }
        return {k: torch.full((batch,), v, dtype=torch.float64) for k, v in values.items()}

    def upper_bounds(self, t_out_c: ArrayLike, u_max_kw: ArrayLike) -> FloatArray:
        """(H, 2) per-hour power bounds, kW, from hourly outdoor temperatures (H,) and the
        limits (2,): lockouts zero a column, the cap bounds each (NaN compares False)."""
        t_out = np.asarray(t_out_c, dtype=np.float64)
        hi = np.tile(np.asarray(u_max_kw, dtype=np.float64), (t_out.shape[0], 1))
        with np.errstate(invalid="ignore"):
            hi[t_out < self.hp_lockout_below_c, 0] = 0.0
            hi[t_out > self.bh_lockout_above_c, 1] = 0.0
        return np.minimum(hi, self.power_cap_kw)


def _hourly_mean_t_out(result: ClosedLoopResult) -> FloatArray:
    """(N,) each step's hourly mean outdoor temperature (the hour the step lies in), °C."""
    hour = np.floor(np.asarray(result.t_h[:-1], dtype=np.float64) + _EPS_H).astype(np.int64)
    _, inverse, counts = np.unique(hour, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=np.asarray(result.t_out_c, dtype=np.float64))
    return (sums / counts)[inverse]


def home_feature_effects(
    result: ClosedLoopResult,
    equipment: Equipment,
    schedule: ComfortSchedule,
    holds: Sequence[Override] = (),
    away: Sequence[Override] = (),
    house: int = 0,
) -> dict[str, float]:
    """What each active feature did in a closed-loop run, for house ``house``.

    Keys (only those of active features): ``max_power_kw`` (largest P_HP + P_BH of a step)
    with ``power_cap_kw``; ``backup_kwh_in_lockout`` (backup energy in hours whose mean
    outdoor temperature is above the balance point); ``hp_kwh_in_lockout`` (heat-pump energy
    in hours below its minimum operating temperature); ``hp_below_min_hours`` (hours with a
    heat-pump power in (0, P_min)); per away period i: ``away{i}_mean_c``, ``away{i}_kwh``,
    ``away{i}_return_c``, ``away{i}_comfort_c``; per hold i: ``hold{i}_mean_c`` and
    ``hold{i}_setpoint_c`` (docs/model.md).

    Parameters
    ----------
    result:
        The closed-loop run.
    equipment:
        The limits and rules that were active.
    schedule:
        The comfort schedule without overrides.
    holds, away:
        The holds and away periods of the run.
    house:
        Index of the house in the run.
    """
    t_h = np.asarray(result.t_h, dtype=np.float64)
    dt = result.dt_h
    hp, bh = result.p_hp_kw[house], result.p_bh_kw[house]
    t_in = result.t_in_c[house]
    out: dict[str, float] = {}
    if math.isfinite(equipment.power_cap_kw):
        out["max_power_kw"] = float((hp + bh).max())
        out["power_cap_kw"] = equipment.power_cap_kw
    if not (math.isnan(equipment.bh_lockout_above_c) and math.isnan(equipment.hp_lockout_below_c)):
        t_out = _hourly_mean_t_out(result)
        if not math.isnan(equipment.bh_lockout_above_c):
            locked = t_out > equipment.bh_lockout_above_c
            out["backup_kwh_in_lockout"] = float(bh[locked].sum() * dt)
            out["bh_lockout_hours"] = float(locked.sum() * dt)
        if not math.isnan(equipment.hp_lockout_below_c):
            locked = t_out < equipment.hp_lockout_below_c
            out["hp_kwh_in_lockout"] = float(hp[locked].sum() * dt)
            out["hp_lockout_hours"] = float(locked.sum() * dt)
    if equipment.hp_min_kw > 0:
        tiny = (hp > 1e-4) & (hp < equipment.hp_min_kw - 1e-6)
        hours = np.floor(t_h[:-1] + _EPS_H)[tiny]
        out["hp_below_min_hours"] = float(np.unique(hours).size)
    ends = t_h[1:]
    for i, period in enumerate(away):
        inside = period.covers(ends)
        if inside.any():
            out[f"away{i}_mean_c"] = float(t_in[1:][inside].mean())
        during = period.covers(t_h[:-1])
        if during.any():
            out[f"away{i}_kwh"] = float((hp + bh)[during].sum() * dt)
        k = int(np.argmin(np.abs(t_h - period.end_h)))
        if abs(t_h[k] - period.end_h) < dt:
            out[f"away{i}_return_c"] = float(t_in[k])
            out[f"away{i}_comfort_c"] = float(schedule.at_hours([period.end_h])[0])
    for i, hold in enumerate(holds):
        inside = hold.covers(ends)
        if inside.any():
            out[f"hold{i}_mean_c"] = float(t_in[1:][inside].mean())
            out[f"hold{i}_setpoint_c"] = hold.target_c
    return out
