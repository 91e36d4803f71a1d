"""The plain-language reason of an MPC plan, built from the plan itself.

Example: "Heat pump at 1.8 kW: pre-heating before the 06:00 comfort step to 21 °C;
backup off: the heat pump covers the load."
"""

from __future__ import annotations

from datetime import UTC, datetime
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import NDArray

from controller.resample import HOUR_S

_ON_KW = 0.05  # below this a power counts as off in words
_NEAR_C = 0.3  # within this the temperature counts as on target


def _clock(ts: int, zone: ZoneInfo) -> str:
    return datetime.fromtimestamp(int(ts), UTC).astimezone(zone).strftime("%H:%M")


def explain_plan(
    *,
    hour_ts: int,
    x_c: NDArray[np.float64],
    u_kw: NDArray[np.float64],
    target_c: NDArray[np.float64],
    x0_c: float,
    p_hp_max_kw: float,
    timezone: str,
    persistence_hours: int = 0,
) -> str:
    """One sentence for the first hour of a plan.

    ``x_c`` (T,) is the planned temperature at the end of each step, ``u_kw`` (T, 2) the
    powers, ``target_c`` (T,) the target for the end of each step; step k starts at
    ``hour_ts + k h``.
    """
    zone = ZoneInfo(timezone)
    p_hp, p_bh = float(u_kw[0, 0]), float(u_kw[0, 1])
    x1, now_target = float(x_c[0]), float(target_c[0])
    end = _clock(hour_ts + HOUR_S, zone)
    rise = np.flatnonzero(target_c > now_target + 0.05)
    fall = np.flatnonzero(target_c < now_target - 0.05)
    if p_hp > _ON_KW:
        head = f"heat pump at {p_hp:.1f} kW"
        if rise.size and x1 > now_target + _NEAR_C:
            k = int(rise[0])
            step = _clock(hour_ts + (k + 1) * HOUR_S, zone)
            why = f"pre-heating before the {step} comfort step to {float(target_c[k]):g} °C"
        elif x0_c < now_target - _NEAR_C:
            why = f"recovering toward {now_target:g} °C from {x0_c:.1f} °C"
        else:
            why = f"holding {now_target:g} °C ({x1:.1f} °C expected at {end})"
    else:
        head = "heat pump off"
        if x1 > now_target + _NEAR_C:
            why = f"coasting above the {now_target:g} °C target ({x1:.1f} °C expected at {end})"
        elif x1 < now_target - _NEAR_C:
            why = (
                f"accepting {x1:.1f} °C at {end} against the {now_target:g} °C target: "
                "heating now would cost more than the discomfort"
            )
        elif fall.size and int(fall[0]) <= 2:
            step = _clock(hour_ts + (int(fall[0]) + 1) * HOUR_S, zone)
            why = f"letting the house cool toward the {step} setback"
        else:
            why = f"the house holds {now_target:g} °C on its own"
    if p_bh > _ON_KW:
        why_bh = (
            "the heat pump alone is at its limit"
            if p_hp >= 0.98 * p_hp_max_kw
            else "sharing the load with the heat pump"
        )
        tail = f"backup heater at {p_bh:.1f} kW: {why_bh}"
    elif p_hp > _ON_KW:
        tail = "backup off: the heat pump covers the load"
    else:
        tail = "backup off"
    text = f"{head}: {why}; {tail}"
    if persistence_hours:
        text += f"; weather for {persistence_hours} of {len(x_c)} h from persistence"
    return text[0].upper() + text[1:] + "."
