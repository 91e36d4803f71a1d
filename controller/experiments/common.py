"""Shared pieces of the experiments: hourly weather and targets on the simulation clock."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.model.schedule import ComfortSchedule
from controller.sim.simulator import SIM_DT_H
from controller.sim.weather import WeatherYear

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class HourlyInputs:
    """Hourly disturbances and comfort targets over N hours from clock time ``t0_h``.

    Attributes
    ----------
    t_h:
        (N,) start of each hour, hours since 00:00 on 1 January of the weather year
        (negative before that: the weather wraps around the year).
    t_out_c, q_sol_wm2:
        (N,) mean outdoor temperature (°C) and global irradiance (W/m²) over each hour,
        the mean of the 5-minute values the house simulator holds.
    target_c:
        (N,) comfort target at the *start* of each hour, °C.
    """

    t_h: FloatArray
    t_out_c: FloatArray
    q_sol_wm2: FloatArray
    target_c: FloatArray


def hourly_inputs(
    weather: WeatherYear, schedule: ComfortSchedule, t0_h: float, hours: int
) -> HourlyInputs:
    """The :class:`HourlyInputs` of ``hours`` hours from the whole hour ``t0_h``.

    Parameters
    ----------
    weather:
        The weather year.
    schedule:
        The comfort schedule.
    t0_h:
        Start, a whole number of hours on the simulation clock.
    hours:
        Number of hours.
    """
    if hours < 1:
        raise ValueError(f"hours: must be ≥ 1, got {hours}")
    per_hour = round(1.0 / SIM_DT_H)
    t_fine = t0_h + SIM_DT_H * np.arange(hours * per_hour)
    t_out = weather.t_out_at(t_fine).reshape(hours, per_hour).mean(axis=1)
    q_sol = weather.ghi_at(t_fine).reshape(hours, per_hour).mean(axis=1)
    t_h = t0_h + np.arange(hours, dtype=np.float64)
    return HourlyInputs(t_h, t_out, q_sol, schedule.at_hours(t_h))
