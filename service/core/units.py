"""Temperatures on the wire are °C: the plausible range of each kind, and °F detection.

A value above a kind's °C range that is a plausible value of that kind in °F is almost
surely °F sent as °C (an indoor 69.8, an outdoor 77): it is rejected with a message
saying so, rather than read as a 70 °C room or a 77 °C afternoon. Values plausible in
neither unit are out of range. A °F value that is also plausible in °C (50 °F outdoors)
cannot be told from it by any rule; the ranges end where the °C readings stop being
plausible, so that everything above is caught.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class TemperatureKind:
    """A kind of temperature: its plausible °C range and the largest plausible °F value
    (``fahrenheit_max``): above ``high_c`` up to that, the value looks like °F."""

    low_c: float
    high_c: float
    fahrenheit_max: float


#: A heated room's reading (a room above 45 °C is a mistake, most often °F).
INDOOR = TemperatureKind(-30.0, 45.0, 95.0)
#: A thermostat setpoint.
SETPOINT = TemperatureKind(5.0, 35.0, 95.0)
#: Outdoor air: above 50 °C it is a desert's record, not a heating day, while 50–130 is
#: ordinary outdoor weather in °F.
OUTDOOR = TemperatureKind(-60.0, 50.0, 130.0)


def fahrenheit_message(value: float, high_c: float, action: str = "send °C") -> str:
    """The rule for a value that looks like °F."""
    celsius = (value - 32.0) * 5.0 / 9.0
    return (
        f"{value:g} is above {high_c:g} °C: it looks like °F ({value:g} °F = "
        f"{celsius:.1f} °C); {action}"
    )


def celsius_problem(value: float, kind: TemperatureKind, action: str = "send °C") -> str | None:
    """Why ``value`` is not a plausible °C temperature of ``kind`` (None when it is)."""
    if not math.isfinite(value):
        return "must be a finite number of °C"
    if kind.high_c < value <= kind.fahrenheit_max:
        return fahrenheit_message(value, kind.high_c, action)
    if not kind.low_c <= value <= kind.high_c:
        return f"must lie in [{kind.low_c:g}, {kind.high_c:g}] °C"
    return None


def kilowatt_problem(value: float, limit_kw: float) -> str | None:
    """Why a power ``value`` (kW) above the equipment's ``limit_kw`` is refused (None: not
    above it). A value ten times the limit or more that is within it once read as watts is
    named so: 1500 in a kW field is almost surely a 1.5 kW reading sent in W, while 3.5
    against a 3 kW limit is just too much."""
    if value <= limit_kw:
        return None
    message = f"above the building's limit of {limit_kw:g} kW"
    if value >= 10.0 * limit_kw and value / 1000.0 <= limit_kw:
        message += (
            f": it looks like watts ({value:g} W = {value / 1000.0:g} kW); send kW (divide by 1000)"
        )
    return message
