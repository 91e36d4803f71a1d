"""Closed-loop runs: any controller against the simulated house, at 5-minute resolution.

A controller is anything with a ``name``, a control period ``period_h`` (a whole number
of 5-minute steps: 5 minutes for the thermostat, an hour for the oracle and the MPC) and
``act(observation) -> (p_hp_kw, p_bh_kw)``. Its powers are held until it acts again; the
simulator clips them to the house's limits. Learned controllers plug in the same way: the
observation carries the telemetry posted so far and perfect weather forecasts.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import pandas as pd
from numpy.typing import NDArray

from controller.model.schedule import ComfortSchedule
from controller.sim.simulator import SIM_DT_H, HouseSimulator, Telemetry, TrueHouse
from controller.sim.weather import WeatherYear, step_times_h

FloatArray = NDArray[np.float64]
ProgressCallback = Callable[[int, int], None]


@dataclass(frozen=True)
class HourlyForecast:
    """Perfect forecast over H hourly steps from a clock time ``t0_h``.

    Attributes
    ----------
    t_out_c, q_sol_wm2:
        (H,) mean outdoor temperature (°C) and irradiance (W/m²) over each hour, i.e. the
        mean of the 5-minute values the simulator will hold.
    x_target_c:
        (H,) target for the indoor temperature at the *end* of each hour.
    """

    t_out_c: FloatArray
    q_sol_wm2: FloatArray
    x_target_c: FloatArray


@dataclass(frozen=True)
class Environment:
    """What a simulated controller may know about the world: weather and comfort target."""

    weather: WeatherYear
    schedule: ComfortSchedule
    dt_h: float = SIM_DT_H

    def hourly_forecast(self, t0_h: float, hours: int) -> HourlyForecast:
        """The forecast of :class:`HourlyForecast` for ``hours`` hours from ``t0_h``."""
        per_hour = round(1.0 / self.dt_h)
        t = t0_h + self.dt_h * np.arange(hours * per_hour)
        t_out = self.weather.t_out_at(t).reshape(hours, per_hour).mean(axis=1)
        q_sol = self.weather.ghi_at(t).reshape(hours, per_hour).mean(axis=1)
        target = self.schedule.at_hours(t0_h + np.arange(1, hours + 1, dtype=float))
        return HourlyForecast(t_out, q_sol, target)


@dataclass(frozen=True)
class Observation:
    """What a controller sees when it acts; arrays are per house, (B,).

    ``step`` counts 5-minute steps from 00:00 of the start day (negative during a warm-up),
    ``t_h`` is the clock in hours since 00:00 on 1 January of the weather year, and
    ``history()`` returns the telemetry posted so far (warm-up included).

    ``true_state`` (B, n) is the simulator's exact state (air, and mass if modelled): it is
    privileged information that only the oracle may use.
    """

    step: int
    t_h: float
    ts: pd.Timestamp
    t_in_c: FloatArray
    t_out_c: FloatArray
    q_sol_wm2: FloatArray
    target_c: float
    env: Environment
    true_state: FloatArray
    history: Callable[[], Telemetry]


class Controller(Protocol):
    """The interface every simulated controller implements."""

    name: str
    period_h: float

    def act(self, obs: Observation) -> tuple[FloatArray, FloatArray]:
        """Heat-pump and backup electrical powers (kW), each (B,), held for ``period_h``."""
        ...


@dataclass(frozen=True)
class ClosedLoopResult:
    """A closed-loop run over N steps of ``dt_h`` hours, for B houses.

    Temperatures are true (noise-free) values at the N + 1 step boundaries ``t_h``;
    powers are those applied over each of the N steps. ``telemetry`` holds what the
    gateway posted (with sensor noise).
    """

    controller: str
    t_h: FloatArray  # (N+1,)
    ts: pd.DatetimeIndex  # (N+1,)
    t_in_c: FloatArray  # (B, N+1)
    target_c: FloatArray  # (N+1,)
    p_hp_kw: FloatArray  # (B, N)
    p_bh_kw: FloatArray  # (B, N)
    t_out_c: FloatArray  # (N,)
    q_sol_wm2: FloatArray  # (N,)
    telemetry: Telemetry
    dt_h: float
    wall_s: float
    # (N+1,) whether the target at each boundary is an away period's (one-sided
    # discomfort in the KPIs); None: no away periods
    away: NDArray[np.bool_] | None = None
    # What the field gateway did (controller.sim.field.FieldStats); None: no field conditions
    field_stats: Any = None


def run_closed_loop(
    truth: TrueHouse,
    env: Environment,
    controller: Controller,
    start_day: int,
    days: float,
    t_in0_c: float | FloatArray | None = None,
    progress: ProgressCallback | None = None,
    warmup_h: float = 0.0,
) -> ClosedLoopResult:
    """Run ``controller`` on the houses ``truth`` for ``days`` days from 00:00 of
    ``start_day``.

    Parameters
    ----------
    truth:
        The simulated houses (B).
    env:
        Weather and comfort schedule.
    controller:
        What decides the powers every step.
    start_day, days:
        First day of the year (0-based) and length of the run, days.
    t_in0_c:
        Initial indoor air temperature, °C (default: the comfort target).
    progress:
        Called as the run advances.
    warmup_h:
        Hours (a whole number of steps) run before 00:00 of ``start_day`` so that the
        controller and the house are settled; dropped from the result (its telemetry
        stays in ``Observation.history``).

    Returns
    -------
    ClosedLoopResult
        The run's 5-minute records and telemetry.
    """
    dt_h = env.dt_h
    t_steps = step_times_h(start_day, days, dt_h)
    n_warm = round(warmup_h / dt_h)
    if warmup_h < 0 or abs(n_warm * dt_h - warmup_h) > 1e-9:
        raise ValueError(f"warmup_h: need a non-negative whole number of steps, got {warmup_h}")
    n_steps = t_steps.shape[0] + n_warm
    every = round(controller.period_h / dt_h)
    if every < 1 or abs(every * dt_h - controller.period_h) > 1e-9:
        raise ValueError(f"{controller.name}: period {controller.period_h} h is not whole steps")
    t0_h = float(t_steps[0]) - n_warm * dt_h
    x0 = env.schedule.at_hours([t0_h])[0] if t_in0_c is None else t_in0_c
    sim = HouseSimulator(truth, env.weather, t0_h, n_steps, x0, dt_h)
    B = truth.batch_size
    stamps = env.weather.timestamps(sim.t_h)
    # Field conditions (controller.sim.field.FieldEnvironment): faults and the gateway mode.
    conditions = getattr(env, "field", None)
    gateway = None
    if conditions is not None:
        from controller.sim.field import FieldGateway

        conditions.prepare(sim)
        gateway = FieldGateway(conditions, controller, truth.u_max_kw)
    started = time.perf_counter()
    u_hp, u_bh = np.zeros(B), np.zeros(B)

    def observe(k: int) -> Observation:
        t_h = float(sim.t_h[k])
        return Observation(
            step=k - n_warm,
            t_h=t_h,
            ts=stamps[k],
            t_in_c=sim.measured_t_in_c(),
            t_out_c=np.full(B, sim.t_out_c[k]),
            q_sol_wm2=np.full(B, sim.q_sol_wm2[k]),
            target_c=float(env.schedule.at_hours([t_h])[0]),
            env=env,
            true_state=sim.state.copy(),
            history=sim.telemetry,
        )

    for k in range(n_steps):
        if gateway is not None:
            u_hp, u_bh = gateway.powers(k, k % every == 0, functools.partial(observe, k))
        elif k % every == 0:
            u_hp, u_bh = controller.act(observe(k))
        sim.step(u_hp, u_bh)
        if progress is not None:
            progress(k + 1, n_steps)
    kept = slice(n_warm, None)
    return ClosedLoopResult(
        controller=controller.name,
        t_h=sim.t_h[kept].copy(),
        ts=stamps[kept],
        t_in_c=sim.z[:, kept, 0].copy(),
        target_c=env.schedule.at_hours(sim.t_h[kept]),
        p_hp_kw=sim.u_kw[:, kept, 0].copy(),
        p_bh_kw=sim.u_kw[:, kept, 1].copy(),
        t_out_c=sim.t_out_c[kept].copy(),
        q_sol_wm2=sim.q_sol_wm2[kept].copy(),
        telemetry=sim.telemetry(start=n_warm),
        dt_h=dt_h,
        wall_s=time.perf_counter() - started,
        away=_away_flags(env.schedule, sim.t_h[kept]),
        field_stats=None if gateway is None else gateway.stats,
    )


def _away_flags(schedule: ComfortSchedule, t_h: FloatArray) -> NDArray[np.bool_] | None:
    """(N+1,) away flags of an override schedule at ``t_h``; None when it has none (a plain
    comfort schedule: :class:`controller.sim.overrides.OverrideSchedule` imports this module)."""
    away_at_hours = getattr(schedule, "away_at_hours", None)
    if away_at_hours is None:
        return None
    flags = np.asarray(away_at_hours(t_h), dtype=bool)
    return flags if bool(flags.any()) else None
