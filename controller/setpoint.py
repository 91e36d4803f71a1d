"""From an hourly power plan to the setpoint an ordinary thermostat needs to realise it.

A setpoint-only gateway (a Home Assistant climate entity, a smart thermostat) cannot apply
a power; it sets the thermostat's setpoint and leaves the power to the thermostat's own
loop, and the plan's end-of-hour temperature as the setpoint realises a plan badly. Each
hour is therefore a **coast** (no heat: the setpoint lies below the lowest planned
temperature of the hour, rounded down), a **pre-heat** (the heat pump near its limit, or
backup planned: above the highest planned temperature, rounded up) or a **track** (the
planned end-of-hour temperature, rounded to the nearest step), with ``backup_allowed``
whether the plan uses backup heat in the hour.

Derivations and details: docs/gateway.md, "From a plan to a setpoint".
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

SetpointMode = Literal["coast", "pre-heat", "track"]


@dataclass(frozen=True)
class SetpointConfig:
    """How a plan's hour becomes a thermostat setpoint (docs/gateway.md, "From a plan to a
    setpoint").

    Attributes
    ----------
    step_c:
        Setpoint resolution, °C (0: unrounded).
    coast_margin_c:
        How far below the hour's lowest planned temperature a coasting setpoint lies, °C.
    boost_margin_c:
        How far above the hour's highest planned temperature a pre-heat setpoint lies, °C.
    backup_margin_c:
        The same when the plan uses backup heat (a staged thermostat needs a larger error
        before its backup stages switch on), °C.
    saturation:
        Relative distance to the heat-pump limit within which an hour counts as full power.
    backup_min_share:
        Share of the backup limit from which planned backup heat counts as used (a staged
        heater delivers its power in stages; a smaller planned trickle is left to the heat
        pump).
    end_of_hour_only:
        Serve the planned end-of-hour temperature, rounded, in every hour (the naive
        translation, kept for comparison), backup allowed as planned.
    off_kw:
        Total planned power (kW) at or below which the hour counts as off.
    """

    step_c: float = 0.5
    coast_margin_c: float = 0.5
    boost_margin_c: float = 1.0
    backup_margin_c: float = 2.0
    saturation: float = 0.05
    backup_min_share: float = 0.5
    end_of_hour_only: bool = False
    off_kw: float = 1e-3

    def __post_init__(self) -> None:
        values = (self.step_c, self.coast_margin_c, self.boost_margin_c, self.backup_margin_c)
        if not all(math.isfinite(v) and v >= 0 for v in values):
            raise ValueError("setpoint margins and step_c must be finite and ≥ 0")
        if not 0 <= self.saturation < 1 or not 0 <= self.backup_min_share <= 1:
            raise ValueError("saturation must lie in [0, 1), backup_min_share in [0, 1]")
        if not self.off_kw >= 0:
            raise ValueError("off_kw must be ≥ 0")


@dataclass(frozen=True)
class HourSetpoint:
    """The setpoint served for one hour of a plan and why."""

    setpoint_c: float
    backup_allowed: bool
    mode: SetpointMode

    def describe(self) -> str:
        """A clause for the plan's reason, e.g. ``thermostat setpoint 22.5 °C (pre-heat)``."""
        return f"thermostat setpoint {self.setpoint_c:g} °C ({self.mode})"

    def describe_mode(self) -> str:
        """A clause for the plan's reason that holds whatever the setpoint's rounding."""
        return {
            "coast": "a thermostat's setpoint lies below the planned temperature, so it "
            "stays off (coast)",
            "pre-heat": "a thermostat's setpoint lies above the planned temperature, so it "
            "heats at its limit (pre-heat)",
            "track": "a thermostat's setpoint is the planned end-of-hour temperature (track)",
        }[self.mode]


def round_setpoint(value_c: float, step_c: float, how: Literal["nearest", "up", "down"]) -> float:
    """``value_c`` on the grid of ``step_c`` (°C; 0: unchanged), rounded as asked."""
    if step_c <= 0:
        return float(value_c)
    units = value_c / step_c
    whole = {"nearest": round(units), "up": math.ceil(units - 1e-9),
             "down": math.floor(units + 1e-9)}[how]  # fmt: skip
    return round(whole * step_c, 6)


def hour_setpoint(
    x0_c: float,
    x1_c: float,
    p_hp_kw: float,
    p_bh_kw: float,
    p_hp_max_kw: float,
    p_bh_max_kw: float,
    config: SetpointConfig | None = None,
) -> HourSetpoint:
    r"""The setpoint that makes a thermostat realise one planned hour.

    Parameters
    ----------
    x0_c, x1_c:
        Planned (estimated) indoor temperature at the start and at the end of the hour, °C.
    p_hp_kw, p_bh_kw:
        The hour's planned heat-pump and backup electrical powers, kW.
    p_hp_max_kw, p_bh_max_kw:
        Heat-pump and backup electrical power limits, kW.
    config:
        Margins and rounding (:class:`SetpointConfig`).
    """
    cfg = config or SetpointConfig()
    low, high = min(x0_c, x1_c), max(x0_c, x1_c)
    if cfg.end_of_hour_only:
        on = p_bh_kw > cfg.off_kw
        return HourSetpoint(round_setpoint(x1_c, cfg.step_c, "nearest"), on, "track")
    backup = p_bh_kw > max(cfg.off_kw, cfg.backup_min_share * p_bh_max_kw)
    if p_hp_kw + p_bh_kw <= cfg.off_kw:
        value = round_setpoint(low - cfg.coast_margin_c, cfg.step_c, "down")
        return HourSetpoint(value, False, "coast")
    if backup or p_hp_kw >= (1.0 - cfg.saturation) * p_hp_max_kw:
        margin = cfg.backup_margin_c if backup else cfg.boost_margin_c
        return HourSetpoint(round_setpoint(high + margin, cfg.step_c, "up"), backup, "pre-heat")
    return HourSetpoint(round_setpoint(x1_c, cfg.step_c, "nearest"), False, "track")
