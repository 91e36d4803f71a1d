"""Comfort schedule: the indoor target temperature x_target for each hour of the day.

The target is piecewise constant over local clock hours: hour ``h`` (0–23) covers
``[h:00, h+1:00)``; by default 21 °C from 06:00 to 22:00 and an 18 °C setback otherwise.
A schedule is one day of 24 targets for every day of the week, or a *weekly* schedule of
seven such days (Monday first, :data:`WEEKDAYS`), with a backward-compatible wire form
(:meth:`ComfortSchedule.from_wire`, :meth:`ComfortSchedule.to_wire`). The simulation clock
``t_h`` is hours since 00:00 on 1 January 2023, a Sunday (:data:`CLOCK_EPOCH_WEEKDAY`).

Derivations and details: docs/model.md, "The comfort schedule".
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


#: Day keys of a weekly schedule, Monday first (``datetime.weekday()`` order).
WEEKDAYS = ("mon", "tue", "wed", "thu", "fri", "sat", "sun")
#: Day groups of the wire form and the days they cover.
DAY_GROUPS = {"weekdays": WEEKDAYS[:5], "weekend": WEEKDAYS[5:]}
#: Weekday (Monday = 0) of the simulation clock's origin, 00:00 on 1 January 2023.
CLOCK_EPOCH_WEEKDAY = 6


@dataclass(frozen=True)
class ComfortSchedule:
    """Target indoor temperature per local hour of the day.

    Attributes
    ----------
    hourly_c:
        24 targets in °C; element ``h`` applies from ``h:00`` to ``h+1:00``. For a weekly
        schedule, Monday's.
    weekly_c:
        ``None`` (every day is ``hourly_c``) or 7 days (Monday first) of 24 targets in °C.
        Seven equal days are stored as ``None``.
    """

    hourly_c: tuple[float, ...]
    weekly_c: tuple[tuple[float, ...], ...] | None = None

    def __post_init__(self) -> None:
        values = _day(self.hourly_c, "schedule")
        weekly = self.weekly_c
        if weekly is not None:
            if len(weekly) != 7:
                raise ScheduleError(f"schedule: need 7 days (Monday first), got {len(weekly)}")
            weekly = tuple(_day(d, f"schedule.{WEEKDAYS[i]}") for i, d in enumerate(weekly))
            values = weekly[0]
            if all(d == values for d in weekly):
                weekly = None
        object.__setattr__(self, "hourly_c", values)
        object.__setattr__(self, "weekly_c", weekly)

    @classmethod
    def weekly(cls, days: Sequence[Sequence[float]]) -> ComfortSchedule:
        """Seven days (Monday first) of 24 targets, °C."""
        if len(days) != 7:
            raise ScheduleError(f"schedule: need 7 days (Monday first), got {len(days)}")
        return cls(tuple(days[0]), tuple(tuple(d) for d in days))

    @property
    def is_weekly(self) -> bool:
        """Whether the days of the week differ."""
        return self.weekly_c is not None

    @property
    def table_c(self) -> NDArray[np.float64]:
        """(7, 24) targets, °C, by weekday (Monday = 0) and local hour."""
        days = self.weekly_c if self.weekly_c is not None else (self.hourly_c,) * 7
        return np.asarray(days, dtype=np.float64)

    def day_c(self, weekday: int) -> tuple[float, ...]:
        """The 24 targets (°C) of ``weekday`` (Monday = 0)."""
        return self.hourly_c if self.weekly_c is None else self.weekly_c[weekday % 7]

    def at_local(self, weekday: ArrayLike, hour: ArrayLike) -> NDArray[np.float64]:
        """Targets (°C) at local weekdays (Monday = 0) and hours (0–23), broadcast."""
        day = np.asarray(weekday, dtype=np.int64) % 7
        return self.table_c[day, np.asarray(hour, dtype=np.int64) % 24]

    @classmethod
    def from_wire(cls, value: Any) -> ComfortSchedule:
        """From the API's form: 24 values (every day), or an object of days (``"mon"`` …
        ``"sun"``) and groups (``"weekdays"``, ``"weekend"``); a day's key wins over its
        group's and every day must be covered (docs/model.md, "The comfort schedule")."""
        if isinstance(value, Mapping):
            keys = set(value)
            unknown = keys - set(WEEKDAYS) - set(DAY_GROUPS)
            if unknown:
                raise ScheduleError(
                    f"schedule: unknown key(s) {sorted(unknown)}; expected "
                    f"{', '.join((*DAY_GROUPS, *WEEKDAYS))}"
                )
            days: dict[str, Any] = {}
            for group, members in DAY_GROUPS.items():
                if group in value:
                    days.update(dict.fromkeys(members, value[group]))
            days.update({d: value[d] for d in WEEKDAYS if d in value})
            missing = [d for d in WEEKDAYS if d not in days]
            if missing:
                raise ScheduleError(f"schedule: no targets for {', '.join(missing)}")
            return cls.weekly([_day(days[d], f"schedule.{d}") for d in WEEKDAYS])
        if isinstance(value, str | bytes) or not isinstance(value, Sequence):
            raise ScheduleError("schedule: need 24 hourly targets or an object of days")
        return cls(tuple(value))

    def to_wire(self) -> list[float] | dict[str, list[float]]:
        """24 values when every day is the same, else ``{"mon": [...], …, "sun": [...]}``."""
        if self.weekly_c is None:
            return list(self.hourly_c)
        return {d: list(day) for d, day in zip(WEEKDAYS, self.weekly_c, strict=True)}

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
        """From 24 values, ``{"hourly_c": [...]}``, day/night keywords, the weekly wire form
        of :meth:`from_wire`, or ``None`` (default)."""
        if config is None:
            return cls.day_night()
        if isinstance(config, Mapping):
            if "hourly_c" in config:
                return cls(tuple(config["hourly_c"]))
            if set(config) & (set(WEEKDAYS) | set(DAY_GROUPS)):
                return cls.from_wire(config)
            allowed = {"day_c", "night_c", "day_start_h", "day_end_h"}
            unknown = set(config) - allowed
            if unknown:
                raise ScheduleError(f"schedule: unknown key(s) {sorted(unknown)}")
            return cls.day_night(**config)
        return cls(tuple(config))

    def at_hours(self, t_h: ArrayLike) -> NDArray[np.float64]:
        """Target (°C) at clock times ``t_h``, any shape: hours since any local midnight, or
        for a weekly schedule since the clock's origin, a Sunday (docs/model.md, "The comfort
        schedule")."""
        t = np.asarray(t_h, dtype=np.float64)
        hour = np.floor(np.mod(t, 24.0) + 1e-9).astype(int) % 24
        if self.weekly_c is None:
            return np.asarray(self.hourly_c, dtype=np.float64)[hour]
        day = (np.floor((t + 1e-9) / 24.0).astype(np.int64) + CLOCK_EPOCH_WEEKDAY) % 7
        return self.table_c[day, hour]

    def at(self, timestamps: pd.DatetimeIndex | ArrayLike) -> NDArray[np.float64]:
        """Target (°C) at each timestamp, by its local weekday and wall-clock hour."""
        ts = (
            timestamps
            if isinstance(timestamps, pd.DatetimeIndex)
            else pd.DatetimeIndex(np.atleast_1d(np.asarray(timestamps)))
        )
        return self.at_local(np.asarray(ts.day_of_week), np.asarray(ts.hour))


def _day(values: Any, where: str) -> tuple[float, ...]:
    if isinstance(values, str | bytes) or not isinstance(values, Sequence):
        raise ScheduleError(f"{where}: need 24 hourly targets")
    try:
        day = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ScheduleError(f"{where}: targets must be numbers") from None
    if len(day) != 24:
        raise ScheduleError(f"{where}: need 24 hourly targets, got {len(day)}")
    if not all(5.0 <= v <= 35.0 for v in day):
        raise ScheduleError(f"{where}: every target must lie in [5, 35] °C")
    return day
