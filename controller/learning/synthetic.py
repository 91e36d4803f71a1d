"""Small synthetic hourly data sets from the 2R1C model, for tests, demos and benchmarks.

The weather is random but reasonable (a daily cycle plus a slow random walk for the
outdoor temperature; clear-sky-shaped irradiance scaled by random cloudiness) and is
not taken from any weather file, so nothing is tuned to one climate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.learning.errors import LearningError
from controller.model.params import ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel, discretise, simulate_hours


@dataclass(frozen=True)
class Weather:
    """(B, N) outdoor temperature (°C) and global irradiance (W/m²)."""

    t_out_c: Tensor
    q_sol_wm2: Tensor


def random_weather(
    batch: int,
    hours: int,
    *,
    seed: int = 0,
    mean_c: float = 5.0,
    daily_amplitude_c: float = 4.0,
    peak_wm2: float = 600.0,
    dtype: torch.dtype = torch.float64,
) -> Weather:
    """Random but plausible heating-season weather, hour 0 being midnight.

    T_out = mean + amplitude·sin(2π(h − 9)/24) + a random walk (σ 0.3 °C/h, mean-reverting);
    Q_sol = peak·max(0, sin(π(h mod 24 − 6)/12))·cloudiness, cloudiness ~ U(0.2, 1) per day.

    Parameters
    ----------
    batch, hours:
        B buildings and N hours.
    seed:
        Seed of the generator.
    mean_c, daily_amplitude_c:
        Mean outdoor temperature and amplitude of its daily cycle, °C.
    peak_wm2:
        Clear-sky solar peak, W/m².
    dtype:
        Dtype of the tensors.

    Returns
    -------
    Weather
        (B, N) outdoor temperature (°C) and solar irradiance (W/m²).
    """
    if batch < 1 or hours < 1:
        raise LearningError(f"hours: need batch ≥ 1 and hours ≥ 1, got {batch}, {hours}")
    gen = torch.Generator().manual_seed(seed)
    h = torch.arange(hours, dtype=dtype)
    walk = torch.zeros(batch, hours, dtype=dtype)
    steps = 0.3 * torch.randn(batch, hours, generator=gen, dtype=dtype)
    for k in range(1, hours):
        walk[:, k] = 0.97 * walk[:, k - 1] + steps[:, k]
    t_out = mean_c + daily_amplitude_c * torch.sin(2 * math.pi * (h - 9) / 24) + walk
    days = -(-hours // 24)
    cloud = 0.2 + 0.8 * torch.rand(batch, days, generator=gen, dtype=dtype)
    shape = torch.clamp(torch.sin(math.pi * ((h % 24) - 6) / 12), min=0.0)
    q_sol = peak_wm2 * shape * cloud.repeat_interleave(24, dim=1)[:, :hours]
    return Weather(t_out_c=t_out, q_sol_wm2=q_sol)


def random_actions(
    batch: int,
    hours: int,
    *,
    seed: int = 0,
    p_hp_max_kw: float = 3.0,
    p_bh_max_kw: float = 3.0,
    p_bh_on: float = 0.15,
    dtype: torch.dtype = torch.float64,
) -> Tensor:
    """(B, N, 2) well-exciting random powers: HP ~ U(0, max) each hour, backup heater on with
    probability ``p_bh_on`` at U(0, max).

    Parameters
    ----------
    batch, hours:
        B buildings and N hours.
    seed:
        Seed of the generator.
    p_hp_max_kw, p_bh_max_kw:
        Heat-pump and backup-heater maxima, kW.
    p_bh_on:
        Probability that the backup heater runs in an hour.
    dtype:
        Dtype of the tensor.
    """
    gen = torch.Generator().manual_seed(seed + 7919)
    hp = p_hp_max_kw * torch.rand(batch, hours, generator=gen, dtype=dtype)
    bh_on = torch.rand(batch, hours, generator=gen, dtype=dtype) < p_bh_on
    bh = p_bh_max_kw * torch.rand(batch, hours, generator=gen, dtype=dtype) * bh_on
    return torch.stack([hp, bh], dim=-1)


def simulate_data(
    params: ThermalParams,
    weather: Weather,
    u_kw: Tensor,
    *,
    x0_c: float | Tensor = 20.0,
    noise_c: float = 0.0,
    seed: int = 0,
    cop: CopModel = DEFAULT_COP,
) -> HourlyData:
    """Hourly data from the model with optional Gaussian sensor noise on t_in.

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    weather:
        (B, N) weather.
    u_kw:
        (B, N, 2) applied powers, kW.
    x0_c:
        Initial indoor temperature, °C (scalar or (B,)).
    noise_c:
        Standard deviation of the sensor noise, °C.
    seed:
        Seed of the noise.
    cop:
        COP model of the heat pump.

    Returns
    -------
    HourlyData
        N hours whose row k holds the temperature at the start of hour k.
    """
    batch, hours = weather.t_out_c.shape
    x0 = torch.as_tensor(x0_c, dtype=weather.t_out_c.dtype).expand(batch).clone()
    x = simulate_hours(
        params,
        x0,
        u_kw[:, : hours - 1],
        weather.t_out_c[:, : hours - 1],
        weather.q_sol_wm2[:, : hours - 1],
        cop=cop,
    )
    t_in = torch.cat([x0[:, None], x], dim=1)
    if noise_c > 0:
        gen = torch.Generator().manual_seed(seed + 104729)
        t_in = t_in + noise_c * torch.randn(t_in.shape, generator=gen, dtype=t_in.dtype)
    return HourlyData.create(
        t_in_c=t_in, t_out_c=weather.t_out_c, q_sol_wm2=weather.q_sol_wm2, u_kw=u_kw
    )


def reactive_thermostat(
    params: ThermalParams,
    weather: Weather,
    setpoint_c: Tensor,
    *,
    x0_c: float | Tensor = 20.0,
    p_hp_max_kw: float = 3.0,
    p_bh_max_kw: float = 3.0,
    gain_kw_per_c: float = 3.0,
    backup_below_c: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> tuple[Tensor, Tensor]:
    """Simulate a reactive (proportional, no look-ahead) thermostat on the model.

    Each hour the heat pump runs at ``gain·(setpoint − x)`` clipped to [0, max]; the backup
    heater adds full power when the room is more than ``backup_below_c`` below the setpoint.

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    weather:
        (B, N) weather.
    setpoint_c:
        (B, N) setpoint, °C.
    x0_c:
        Initial indoor temperature, °C (scalar or (B,)).
    p_hp_max_kw, p_bh_max_kw:
        Heat-pump and backup-heater maxima, kW.
    gain_kw_per_c:
        Proportional gain of the heat pump, kW/°C.
    backup_below_c:
        Error beyond which the backup heater runs, °C.
    cop:
        COP model of the heat pump.

    Returns
    -------
    tuple of Tensor
        (B, N+1) temperatures (x0 first) and (B, N, 2) applied powers (kW).
    """
    batch, hours = weather.t_out_c.shape
    dyn = discretise(params, weather.t_out_c, weather.q_sol_wm2, cop=cop)
    x = torch.as_tensor(x0_c, dtype=weather.t_out_c.dtype).expand(batch).clone()
    xs, us = [x], []
    for k in range(hours):
        err = setpoint_c[:, k] - x
        hp = torch.clamp(gain_kw_per_c * err, 0.0, p_hp_max_kw)
        bh = torch.where(err > backup_below_c, torch.full_like(x, p_bh_max_kw), torch.zeros_like(x))
        u = torch.stack([hp, bh], dim=-1)
        x = dyn.A[:, k] * x + (dyn.Bu[:, k] * u).sum(-1) + dyn.f[:, k]
        xs.append(x)
        us.append(u)
    return torch.stack(xs, dim=1), torch.stack(us, dim=1)
