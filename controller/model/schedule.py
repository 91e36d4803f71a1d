"""Comfort schedule: the indoor target temperature x_target for each hour of the day.

The target is piecewise constant over local clock hours: hour ``h`` (0–23) covers
``[h:00, h+1:00)``. By default it is 21 °C from 06:00 to 22:00 and an 18 °C setback
otherwise.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray


class ScheduleError(ValueError):
    """A malformed comfort schedule."""


@dataclass(frozen=True)
class ComfortSchedule:
    """Target indoor temperature per local hour of the day.

    Attributes
    ----------
    hourly_c:
        24 targets in °C; element ``h`` applies from ``h:00`` to ``h+1:00``.
    """

    hourly_c: tuple[float, ...]

    def __post_init__(self) -> None:
        values = tuple(float(v) for v in self.hourly_c)
        if len(values) != 24:
            raise ScheduleError(f"schedule: need 24 hourly targets, got {len(values)}")
        if not all(5.0 <= v <= 35.0 for v in values):
            raise ScheduleError("schedule: every target must lie in [5, 35] °C")
        object.__setattr__(self, "hourly_c", values)

    @classmethod
    def day_night(
        cls,
        day_c: float = 21.0,
        night_c: float = 18.0,
        day_start_h: int = 6,
        day_end_h: int = 22,
    ) -> ComfortSchedule:
        """``day_c`` from ``day_start_h``:00 to ``day_end_h``:00, ``night_c`` otherwise.

        Parameters
        ----------
        day_c, night_c:
            Day and night comfort targets, °C.
        day_start_h, day_end_h:
            Local hours at which the day starts and ends.
        """
        if not 0 <= day_start_h <= day_end_h <= 24:
            raise ScheduleError(
                f"schedule: need 0 ≤ day_start_h ≤ day_end_h ≤ 24, got {day_start_h}, {day_end_h}"
            )
        return cls(tuple(day_c if day_start_h <= h < day_end_h else night_c for h in range(24)))

    @classmethod
    def from_config(cls, config: Mapping[str, Any] | Sequence[float] | None) -> ComfortSchedule:
        """From 24 values, ``{"hourly_c": [...]}``, day/night keywords, or ``None`` (default)."""
        if config is None:
            return cls.day_night()
        if isinstance(config, Mapping):
            if "hourly_c" in config:
                return cls(tuple(config["hourly_c"]))
            allowed = {"day_c", "night_c", "day_start_h", "day_end_h"}
            unknown = set(config) - allowed
            if unknown:
                raise ScheduleError(f"schedule: unknown key(s) {sorted(unknown)}")
            return cls.day_night(**config)
        return cls(tuple(config))

    def at_hours(self, t_h: ArrayLike) -> NDArray[np.float64]:
        """Target (°C) at clock times ``t_h`` in hours since any local midnight, any shape."""
        hour = np.floor(np.mod(np.asarray(t_h, dtype=np.float64), 24.0) + 1e-9).astype(int) % 24
        return np.asarray(self.hourly_c, dtype=np.float64)[hour]

    def at(self, timestamps: pd.DatetimeIndex | ArrayLike) -> NDArray[np.float64]:
        """Target (°C) at each timestamp, by its local wall-clock hour."""
        ts = (
            timestamps
            if isinstance(timestamps, pd.DatetimeIndex)
            else pd.DatetimeIndex(np.atleast_1d(np.asarray(timestamps)))
        )
        return np.asarray(self.hourly_c, dtype=np.float64)[np.asarray(ts.hour)]
