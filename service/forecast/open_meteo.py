"""Open-Meteo forecast client: request URL, response parsing, and a stdlib fetch.

Open-Meteo's hourly ``temperature_2m`` is instantaneous at each timestamp, while
``shortwave_radiation`` at timestamp T is the mean over the hour before T. The daemon labels
hours by their start, [h, h + 1), so hour h gets

* ``t_out_c`` = (temperature(h) + temperature(h + 1)) / 2 (trapezoidal hourly mean), and
* ``q_sol_wm2`` = radiation(h + 1) (the mean over [h, h + 1)).

Temperatures must be °C: a response whose ``hourly_units`` names another unit for
``temperature_2m`` (°F from a misconfigured mirror or proxy) is refused, and an hour whose
temperature at either end is outside the plausible outdoor range
(:data:`service.core.units.OUTDOOR`) is left out, as an hour with a null is: persistence fills it,
nothing is invented.
"""

from __future__ import annotations

import json
import math
import urllib.request
from collections.abc import Callable, Mapping
from datetime import UTC, datetime, timedelta
from typing import Any
from urllib.parse import urlencode

from controller.units import HOUR_S
from service.core.units import OUTDOOR
from service.repo.forecasts import ForecastHour

BASE_URL = "https://api.open-meteo.com/v1/forecast"
HOURLY = ("temperature_2m", "shortwave_radiation")


class OpenMeteoError(RuntimeError):
    """A request that failed or a response that cannot be parsed."""


def build_url(
    latitude: float, longitude: float, *, forecast_days: int = 2, base_url: str = BASE_URL
) -> str:
    """The request URL for hourly temperature and shortwave radiation, in UTC epoch seconds."""
    if not (-90 <= latitude <= 90 and -180 <= longitude <= 180):
        raise OpenMeteoError(f"no such place: latitude {latitude}, longitude {longitude}")
    if not 1 <= forecast_days <= 16:
        raise OpenMeteoError(f"forecast_days must lie in [1, 16], got {forecast_days}")
    query = {
        "latitude": f"{latitude:.4f}",
        "longitude": f"{longitude:.4f}",
        "hourly": ",".join(HOURLY),
        "timezone": "GMT",
        "timeformat": "unixtime",
        "forecast_days": str(forecast_days),
    }
    return f"{base_url}?{urlencode(query)}"


def _epoch(value: Any, offset_s: int) -> int:
    if isinstance(value, int | float) and not isinstance(value, bool):
        return int(value)
    if isinstance(value, str):
        # ISO times without offset are local to the response's utc_offset_seconds.
        local = datetime.fromisoformat(value).replace(tzinfo=UTC)
        return int((local - timedelta(seconds=offset_s)).timestamp())
    raise OpenMeteoError(f"unreadable time {value!r}")


def _number(value: Any) -> float | None:
    if value is None or isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None


def _plausible(t_c: float | None) -> float | None:
    """An outdoor temperature outside the plausible °C range counts as missing."""
    return t_c if t_c is not None and OUTDOOR.low_c <= t_c <= OUTDOOR.high_c else None


def parse_response(doc: Mapping[str, Any]) -> list[ForecastHour]:
    """Hourly (hour start, t_out_c, q_sol_wm2) from an Open-Meteo forecast response.

    Hours whose inputs are null or not consecutive are left out, never invented.
    """
    try:
        hourly = doc["hourly"]
        offset = int(doc.get("utc_offset_seconds", 0))
        times = [_epoch(t, offset) for t in hourly["time"]]
        temps = [_plausible(_number(v)) for v in hourly["temperature_2m"]]
        rads = [_number(v) for v in hourly["shortwave_radiation"]]
    except (KeyError, TypeError, ValueError) as exc:
        raise OpenMeteoError(f"unexpected Open-Meteo response: {exc}") from None
    if not len(times) == len(temps) == len(rads):
        raise OpenMeteoError("Open-Meteo hourly arrays differ in length")
    units = doc.get("hourly_units")
    unit = units.get("temperature_2m", "°C") if isinstance(units, Mapping) else "°C"
    if unit != "°C":
        hint = " (it looks like °F)" if "F" in str(unit) else ""
        raise OpenMeteoError(f"Open-Meteo temperature_2m is in {unit!r}{hint}; need °C")
    out: list[ForecastHour] = []
    for i in range(len(times) - 1):
        t0, t1, rad = temps[i], temps[i + 1], rads[i + 1]
        if times[i + 1] - times[i] != HOUR_S or times[i] % HOUR_S:
            continue
        if t0 is None or t1 is None or rad is None:
            continue
        out.append((times[i], (t0 + t1) / 2, max(rad, 0.0)))
    return out


def fetch_forecast(
    latitude: float,
    longitude: float,
    *,
    forecast_days: int = 2,
    timeout_s: float = 10.0,
    opener: Callable[..., Any] = urllib.request.urlopen,
) -> list[ForecastHour]:
    """GET the forecast and parse it (``opener`` is injectable for tests)."""
    url = build_url(latitude, longitude, forecast_days=forecast_days)
    try:
        with opener(url, timeout=timeout_s) as response:
            doc = json.loads(response.read())
    except (OSError, ValueError) as exc:
        raise OpenMeteoError(f"Open-Meteo request failed: {exc}") from None
    return parse_response(doc)
