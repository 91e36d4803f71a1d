"""Hourly typical-year weather (TMY3 or EPW) read with ``pvlib.iotools``.

A typical meteorological year is spliced from different calendar years, so it is indexed
by position only: row ``i`` (0-based) of an 8760-row file is the hour that *ends* at
``t = i + 1`` hours after 00:00 on 1 January (local standard time of the file, no DST).

Derivations and details: docs/simulation.md, "Weather".
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike, NDArray
from pvlib import iotools

DEFAULT_WEATHER = "greensboro"
NOMINAL_YEAR = 2023  # not a leap year, so day-of-year and calendar date agree with the TMY

_PVLIB_DATA = Path(iotools.__file__).resolve().parent.parent / "data"
BUILTIN_WEATHER: dict[str, Path] = {
    # Greensboro Piedmont Triad International, NC (USAF 723170), TMY3, shipped with pvlib.
    "greensboro": _PVLIB_DATA / "723170TYA.CSV",
}

FloatArray = NDArray[np.float64]


class WeatherError(ValueError):
    """Unknown weather name, unreadable or implausible weather file, or a bad period."""


@dataclass(frozen=True)
class WeatherYear:
    """One typical year of hourly outdoor temperature and global horizontal irradiance.

    Attributes
    ----------
    name:
        Short name or file path it was read from.
    t_out_c:
        (H,) dry-bulb temperature in °C at the end of each hour (H = 8760, or 8784).
    ghi_wm2:
        (H,) global horizontal irradiance in W/m², mean over each hour.
    utc_offset_h:
        Fixed offset of the file's local standard time from UTC, hours (e.g. -5).
    """

    name: str
    t_out_c: FloatArray
    ghi_wm2: FloatArray
    utc_offset_h: float = 0.0

    def __post_init__(self) -> None:
        t_out = np.asarray(self.t_out_c, dtype=np.float64)
        ghi = np.asarray(self.ghi_wm2, dtype=np.float64)
        if t_out.ndim != 1 or t_out.shape != ghi.shape or t_out.shape[0] < 48:
            raise WeatherError(
                f"weather {self.name}: need equal-length hourly series of ≥ 48 hours, "
                f"got {t_out.shape} and {ghi.shape}"
            )
        if not (np.isfinite(t_out).all() and (np.abs(t_out) < 70.0).all()):
            raise WeatherError(f"weather {self.name}: dry-bulb temperature missing or implausible")
        if not (np.isfinite(ghi).all() and (ghi >= 0.0).all() and (ghi < 1500.0).all()):
            raise WeatherError(f"weather {self.name}: irradiance missing or outside [0, 1500) W/m²")
        object.__setattr__(self, "t_out_c", t_out)
        object.__setattr__(self, "ghi_wm2", ghi)

    @property
    def hours(self) -> int:
        """Length H of the year in hours (the wrap-around period of the clock)."""
        return int(self.t_out_c.shape[0])

    def t_out_at(self, t_h: ArrayLike) -> FloatArray:
        """Outdoor temperature (°C) at clock times ``t_h`` (hours, any shape), interpolated."""
        hours = np.arange(1, self.hours + 1, dtype=np.float64)
        return np.interp(np.asarray(t_h, dtype=np.float64), hours, self.t_out_c, period=self.hours)

    def ghi_at(self, t_h: ArrayLike) -> FloatArray:
        """Global horizontal irradiance (W/m², ≥ 0) at clock times ``t_h``, interpolated."""
        mids = np.arange(self.hours, dtype=np.float64) + 0.5
        return np.interp(np.asarray(t_h, dtype=np.float64), mids, self.ghi_wm2, period=self.hours)

    def timestamps(self, t_h: ArrayLike, year: int = NOMINAL_YEAR) -> pd.DatetimeIndex:
        """Timezone-aware timestamps (the file's fixed UTC offset) of clock times ``t_h``."""
        tz = dt.timezone(dt.timedelta(hours=self.utc_offset_h))
        epoch = pd.Timestamp(year=year, month=1, day=1, tz=tz)
        offsets = pd.to_timedelta(np.asarray(t_h, dtype=np.float64).ravel() * 3600.0, unit="s")
        return pd.DatetimeIndex(epoch + offsets).round("s")


def day_start_h(start_day: int) -> float:
    """Clock time (hours) of 00:00 on day-of-year ``start_day`` (1 = 1 January)."""
    if not 1 <= int(start_day) <= 366:
        raise WeatherError(f"start_day: must be a day of the year in 1..366, got {start_day}")
    return 24.0 * (int(start_day) - 1)


def step_times_h(start_day: int, days: float, dt_h: float = 5.0 / 60.0) -> FloatArray:
    """(N,) start times of the ``dt_h`` steps covering ``days`` days from ``start_day``."""
    if days <= 0:
        raise WeatherError(f"days: must be positive, got {days}")
    n_steps = round(24.0 * days / dt_h)
    if n_steps < 1 or abs(n_steps * dt_h - 24.0 * days) > 1e-9:
        raise WeatherError(f"days: {days} d is not a whole number of {dt_h * 60:g}-minute steps")
    return day_start_h(start_day) + dt_h * np.arange(n_steps, dtype=np.float64)


def _brief(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise WeatherError(f"weather: no such file {str(path)!r}")


def _first_row_is_jan_1(month: int, day: int, hour: int, source: str) -> None:
    if (month, day, hour) != (1, 1, 1):
        raise WeatherError(
            f"weather {source}: first row must be the hour ending 01:00 on 1 January, "
            f"got month {month}, day {day}, hour {hour}"
        )


def read_tmy3(path: str | Path) -> WeatherYear:
    """Read a TMY3 file (NSRDB CSV format) with :func:`pvlib.iotools.read_tmy3`."""
    path = Path(path)
    _check_file(path)
    try:
        data, meta = iotools.read_tmy3(str(path), map_variables=True)
        month, day = (int(x) for x in str(data.iloc[0]["Date (MM/DD/YYYY)"]).split("/")[:2])
        hour = int(str(data.iloc[0]["Time (HH:MM)"]).split(":")[0])
        t_out, ghi, tz = data["temp_air"].to_numpy(), data["ghi"].to_numpy(), meta["TZ"]
    except (OSError, ValueError, KeyError, IndexError, UnicodeDecodeError) as exc:
        raise WeatherError(
            f"weather {str(path)!r}: not a readable TMY3 file ({_brief(exc)})"
        ) from exc
    _first_row_is_jan_1(month, day, hour, str(path))
    return WeatherYear(str(path), t_out, ghi, float(tz))


def read_epw(path: str | Path) -> WeatherYear:
    """Read an EnergyPlus weather (EPW) file with :func:`pvlib.iotools.read_epw`."""
    path = Path(path)
    _check_file(path)
    try:
        data, meta = iotools.read_epw(str(path))
        first = data.iloc[0]
        month, day, hour = int(first["month"]), int(first["day"]), int(first["hour"])
        t_out, ghi, tz = data["temp_air"].to_numpy(), data["ghi"].to_numpy(), meta["TZ"]
    except (OSError, ValueError, KeyError, IndexError, UnicodeDecodeError) as exc:
        raise WeatherError(
            f"weather {str(path)!r}: not a readable EPW file ({_brief(exc)})"
        ) from exc
    _first_row_is_jan_1(month, day, hour, str(path))
    return WeatherYear(str(path), t_out, ghi, float(tz))


def load_weather(source: str | Path = DEFAULT_WEATHER) -> WeatherYear:
    """A built-in weather year by short name (see :data:`BUILTIN_WEATHER`) or a file path.

    Files ending in ``.epw`` are read as EPW, anything else as TMY3. URLs are refused:
    the simulator never reaches the network.

    Raises
    ------
    WeatherError
        For an unknown name, a missing or unreadable file, or implausible values.
    """
    text = str(source)
    if text.lower() in BUILTIN_WEATHER:
        return _named(text.lower())
    if "://" in text or text.lower().startswith("http"):
        raise WeatherError(f"weather: URLs are not supported, got {text!r}")
    path = Path(text).expanduser()
    if not path.exists():
        known = ", ".join(sorted(BUILTIN_WEATHER))
        raise WeatherError(f"weather: {text!r} is neither a built-in name ({known}) nor a file")
    return read_epw(path) if path.suffix.lower() == ".epw" else read_tmy3(path)


def _named(name: str) -> WeatherYear:
    year = read_tmy3(BUILTIN_WEATHER[name])
    return WeatherYear(name, year.t_out_c, year.ghi_wm2, year.utc_offset_h)
