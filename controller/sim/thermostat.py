r"""The "existing controller": a reactive PI thermostat with staged backup heat.

Every 5 minutes, with error :math:`e = x_{target} - T_{measured}` (°C),

.. math::

    P_{HP} = \mathrm{clip}(K_p e + I,\ 0,\ P_{HP}^{max}), \qquad
    I \leftarrow \mathrm{clip}(I + K_p\,e\,\Delta t / T_i,\ 0,\ P_{HP}^{max})

where the integral only moves while the output is unsaturated or the error drives it back
(conditional-integration anti-windup). Backup heat comes in stages: stage ``i`` switches on
when :math:`e` exceeds ``backup_bands_c[i]`` and off again when it falls below that band
less ``hysteresis_c``; each stage adds :math:`P_{BH}^{max}/n_{stages}`. It knows nothing
of the weather ahead, which is what makes it a useful, honest baseline — and the source of
the historical data imitation learning starts from (:func:`thermostat_history`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.sim.closed_loop import Environment, Observation, run_closed_loop
from controller.sim.simulator import SIM_DT_H, Telemetry, TrueHouse

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ThermostatConfig:
    """Tuning of the PI thermostat.

    Attributes
    ----------
    kp_kw_per_c:
        Proportional gain (kW of heat-pump electrical power per °C of error); ``None``
        scales it to each house: full heat-pump power at 1 °C of error.
    ti_h:
        Integral time, hours.
    backup_bands_c:
        Error (°C) above which each backup stage switches on, ascending.
    hysteresis_c:
        How far (°C) the error must fall below a band before its stage switches off.
    period_h:
        Control period, hours.
    """

    kp_kw_per_c: float | None = None
    ti_h: float = 1.0
    backup_bands_c: tuple[float, ...] = (1.5, 2.5)
    hysteresis_c: float = 0.75
    period_h: float = SIM_DT_H

    def __post_init__(self) -> None:
        bands = tuple(self.backup_bands_c)
        if not bands or any(b <= 0 for b in bands) or list(bands) != sorted(bands):
            raise ValueError("backup_bands_c: need positive, ascending bands")
        if self.ti_h <= 0 or self.period_h <= 0 or self.hysteresis_c < 0:
            raise ValueError("ti_h and period_h must be positive, hysteresis_c non-negative")
        if self.kp_kw_per_c is not None and self.kp_kw_per_c <= 0:
            raise ValueError("kp_kw_per_c: must be positive")


class ThermostatController:
    """PI thermostat for B houses with limits ``u_max_kw`` (B, 2); see the module docstring."""

    name = "thermostat"

    def __init__(self, u_max_kw: FloatArray, config: ThermostatConfig | None = None) -> None:
        self.config = config or ThermostatConfig()
        self.u_max_kw = np.asarray(u_max_kw, dtype=float)
        self.period_h = self.config.period_h
        hp_max = self.u_max_kw[:, 0]
        kp = self.config.kp_kw_per_c
        self.kp = hp_max / 1.0 if kp is None else np.full_like(hp_max, kp)
        self.integral_kw = np.zeros_like(hp_max)
        self.bands_c = np.asarray(self.config.backup_bands_c, dtype=float)
        self.stage_on = np.zeros((hp_max.shape[0], self.bands_c.shape[0]), dtype=bool)

    def act(self, obs: Observation) -> tuple[FloatArray, FloatArray]:
        """Powers (kW) from the measured indoor temperature; updates the PI and stages."""
        return self.act_on(obs.t_in_c, obs.target_c)

    def act_on(
        self, t_in_c: FloatArray, target_c: float | FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """:meth:`act` from the indoor temperatures (B,) and the target(s), °C."""
        error = target_c - t_in_c
        hp_max = self.u_max_kw[:, 0]
        raw = self.kp * error + self.integral_kw
        p_hp = np.clip(raw, 0.0, hp_max)
        winding_up = ((raw >= hp_max) & (error > 0)) | ((raw <= 0) & (error < 0))
        step = self.kp * error * self.period_h / self.config.ti_h
        self.integral_kw = np.clip(self.integral_kw + np.where(winding_up, 0.0, step), 0.0, hp_max)
        on = error[:, None] > self.bands_c
        off = error[:, None] < self.bands_c - self.config.hysteresis_c
        self.stage_on = (self.stage_on | on) & ~off
        p_bh = self.stage_on.mean(axis=1) * self.u_max_kw[:, 1]
        return p_hp, p_bh


def thermostat_history(
    truth: TrueHouse,
    env: Environment,
    start_day: int,
    days: float,
    config: ThermostatConfig | None = None,
    warmup_h: float = 0.0,
) -> Telemetry:
    """Telemetry of the thermostat running the houses: the historical data a utility has.

    Parameters
    ----------
    truth:
        The simulated houses (B).
    env:
        Weather and comfort schedule.
    start_day, days:
        First day of the year (0-based, from 00:00) and length, days.
    config:
        The thermostat's options (default :class:`ThermostatConfig`).
    warmup_h:
        Warm-up hours before ``start_day``, dropped from the telemetry.

    Returns
    -------
    Telemetry
        5-minute telemetry of the B houses.
    """
    controller = ThermostatController(truth.u_max_kw, config)
    return run_closed_loop(truth, env, controller, start_day, days, warmup_h=warmup_h).telemetry
