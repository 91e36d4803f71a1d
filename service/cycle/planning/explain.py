"""The plain-language reason of an MPC plan, built from the plan itself.

Example: "Heat pump at 1.8 kW: pre-heating before the 06:00 comfort step to 21 °C;
backup off: the heat pump covers the load."
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import NDArray

from controller.units import HOUR_S
from service.cycle.hour_inputs import CycleInputs, lockouts

_ON_KW = 0.05  # below this a power counts as off in words
_NEAR_C = 0.3  # within this the temperature counts as on target


def explain_context(inputs: CycleInputs) -> dict[str, Any]:
    """The home context of :func:`explain_plan` from a cycle's inputs."""
    hp_locked, bh_locked = lockouts(inputs)
    return {
        "target_source": inputs.plan_target_source,
        "price_usd_per_kwh": inputs.plan_price_usd_per_kwh,
        "hp_locked": hp_locked,
        "bh_locked": bh_locked,
        "band_c": inputs.home.comfort_band_c,
        "min_indoor_c": inputs.home.min_indoor_c,
    }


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
    target_source: tuple[str, ...] = (),
    price_usd_per_kwh: NDArray[np.float64] | None = None,
    hp_locked: NDArray[np.bool_] | None = None,
    bh_locked: NDArray[np.bool_] | None = None,
    band_c: float = 0.0,
    min_indoor_c: float | None = None,
) -> str:
    """One sentence for the first hour of a plan.

    ``x_c`` (T,) is the planned temperature at the end of each step, ``u_kw`` (T, 2) the
    powers, ``target_c`` (T,) the target for the end of each step; step k starts at
    ``hour_ts + k h``. Optional context: ``target_source`` (T,) hold | away | schedule,
    the hourly price (T,), lockouts of each step (T,), the comfort band half-width and
    the comfort floor (°C).

    The backup's phrase never says the heat pump covers the load while the house is below
    its target and the heat pump is at its limit.
    """
    zone = ZoneInfo(timezone)
    bh_locked_now = bh_locked is not None and len(bh_locked) > 0 and bool(bh_locked[0])
    base = _explain_core(
        hour_ts, x_c, u_kw, target_c, x0_c, p_hp_max_kw, zone, target_source, bh_locked_now
    )
    if min_indoor_c is not None and x0_c < min_indoor_c - 0.05:
        base = f"{x0_c:.1f} °C is below the {min_indoor_c:g} °C comfort floor; {base}"
    extras = _context(
        hour_ts, u_kw, target_c, zone, target_source, price_usd_per_kwh, hp_locked, bh_locked,
        band_c, float(x_c[0]),
    )  # fmt: skip
    text = "; ".join(p for p in [*extras[:1], base, *extras[1:]] if p)
    if persistence_hours:
        text += f"; weather for {persistence_hours} of {len(x_c)} h from persistence"
    return text[0].upper() + text[1:] + "."


def _until(hour_ts: int, source: tuple[str, ...], kind: str, zone: ZoneInfo) -> str:
    """When the ``kind`` of step 0's end stops, in words ("until 18:00" or "for the whole
    24 h plan"); ``source`` is per end of step."""
    k = next((i for i, s in enumerate(source) if s != kind), None)
    if k is None:
        return f"for the whole {len(source)} h plan"
    return f"until {_clock(hour_ts + (k + 1) * HOUR_S, zone)}"


def _context(
    hour_ts: int,
    u_kw: NDArray[np.float64],
    target_c: NDArray[np.float64],
    zone: ZoneInfo,
    source: tuple[str, ...],
    price: NDArray[np.float64] | None,
    hp_locked: NDArray[np.bool_] | None,
    bh_locked: NDArray[np.bool_] | None,
    band_c: float,
    x1: float,
) -> list[str]:
    """Phrases around the core sentence; the first (hold/away) goes before it."""
    out: list[str] = []
    if source and source[0] == "hold":
        out.append(
            f"hold at {float(target_c[0]):g} °C active {_until(hour_ts, source, 'hold', zone)}"
        )
    elif source and source[0] == "away":
        k = next((i for i, s in enumerate(source) if s != "away"), None)
        if k is None:
            out.append(f"away: holding the lower {float(target_c[0]):g} °C target")
        else:
            back = _clock(hour_ts + (k + 1) * HOUR_S, zone)
            out.append(
                f"away {_until(hour_ts, source, 'away', zone)} at {float(target_c[0]):g} °C; "
                f"the house is planned to be at {float(target_c[k]):g} °C for the return at {back}"
            )
    else:
        out.append("")
    p_hp, p_bh = float(u_kw[0, 0]), float(u_kw[0, 1])
    if price is not None and len(price) and float(price.max() - price.min()) > 1e-9:
        now, lo, hi = float(price[0]), float(price.min()), float(price.max())
        if p_hp + p_bh > _ON_KW and now <= lo + 0.25 * (hi - lo):
            out.append(f"heating at the cheap price ({now:.3g} $/kWh, up to {hi:.3g} later)")
        elif now >= hi - 0.25 * (hi - lo):
            k = int(np.argmin(price))
            out.append(
                f"energy is expensive now ({now:.3g} $/kWh); cheapest at "
                f"{_clock(hour_ts + k * HOUR_S, zone)} ({lo:.3g} $/kWh)"
            )
    if hp_locked is not None and len(hp_locked) and bool(hp_locked[0]):
        out.append("heat pump locked out: too cold outside for it")
    if bh_locked is not None and len(bh_locked) and bool(bh_locked[0]):
        out.append("backup locked out: warmer outside than the balance point")
    if band_c > 0:
        t = float(target_c[0])
        inside = t - band_c - 1e-9 <= x1 <= t + band_c + 1e-9
        where = "inside" if inside else "outside"
        out.append(f"{x1:.1f} °C is {where} the {t - band_c:g}–{t + band_c:g} °C comfort band")
    return out


def _explain_core(
    hour_ts: int,
    x_c: NDArray[np.float64],
    u_kw: NDArray[np.float64],
    target_c: NDArray[np.float64],
    x0_c: float,
    p_hp_max_kw: float,
    zone: ZoneInfo,
    source: tuple[str, ...],
    bh_locked: bool = False,
) -> str:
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
            if source and source[0] == "away" and k < len(source) and source[k] != "away":
                why = f"pre-heating for the return at {step} ({float(target_c[k]):g} °C)"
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
    elif p_hp > _ON_KW and p_hp >= 0.98 * p_hp_max_kw and min(x0_c, x1) < now_target - _NEAR_C:
        tail = (
            "backup off: locked out above the balance point, with the heat pump at its limit"
            if bh_locked
            else "backup off although the heat pump is at its limit: the shortfall below the "
            "target costs less than backup heat"
        )
    elif p_hp > _ON_KW:
        tail = "backup off: the heat pump covers the load"
    else:
        tail = "backup off"
    return f"{head}: {why}; {tail}"
