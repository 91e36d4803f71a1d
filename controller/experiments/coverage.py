"""Coverage study of the stated 95 % intervals of θ_state.

Houses are drawn inside the physical bounds (uniform in the bounded parameterisation's
raw space on [−``spread``, ``spread``]^6, i.e. log-uniform for C, R_m and R_out), each
with its own random heating-season weather (:mod:`controller.learning.synthetic`), a
reactive thermostat with a day/night schedule (so the backup heater runs in some
recoveries only), a thermostat history of 3–14 days, Gaussian sensor noise and the
sensor's 0.1 °C rounding. Each history is fitted as the agent's warm start fits it
(:func:`~controller.learning.sysid.fit_state_multistart`, Levenberg–Marquardt from
several starts), its intervals computed by
:func:`~controller.learning.identifiability.identifiability`, and the study counts, per
parameter, the fits whose interval holds the true value.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.learning.identifiability import Identifiability, identifiability
from controller.learning.synthetic import random_weather, reactive_thermostat
from controller.learning.sysid import SysIdConfig, fit_state_multistart
from controller.model.params import STATE_NAMES, BoundedParameterisation, ParamBounds, ThermalParams


@dataclass(frozen=True)
class CoverageResult:
    """Outcome of :func:`coverage_study` over F fits.

    Attributes
    ----------
    truth, estimate:
        (F, 6) true and fitted θ_state.
    ci_low, ci_high:
        (F, 6) the stated 95 % intervals.
    covered:
        (F, 6) bool, truth inside its interval.
    identified:
        (F, 6) bool, reported as identified.
    days:
        (F,) history length in days.
    """

    truth: Tensor
    estimate: Tensor
    ci_low: Tensor
    ci_high: Tensor
    covered: Tensor
    identified: Tensor
    days: Tensor

    def rates(self) -> dict[str, float]:
        """Per parameter, the fraction of fits whose interval holds the truth."""
        rate = self.covered.to(torch.float64).mean(0)
        return {n: float(rate[j]) for j, n in enumerate(STATE_NAMES)}

    def identified_rates(self) -> dict[str, float]:
        """Per parameter, the fraction of fits reporting it identified."""
        rate = self.identified.to(torch.float64).mean(0)
        return {n: float(rate[j]) for j, n in enumerate(STATE_NAMES)}


def draw_houses(count: int, *, seed: int = 0, spread: float = 1.5) -> ThermalParams:
    """``count`` houses inside the default bounds (see the module docstring)."""
    gen = torch.Generator().manual_seed(seed)
    raw = spread * (2 * torch.rand(count, 6, generator=gen, dtype=torch.float64) - 1)
    return BoundedParameterisation(ParamBounds()).to_params(raw).detach()


def thermostat_histories(
    truth: ThermalParams,
    *,
    seed: int = 0,
    min_days: int = 3,
    max_days: int = 14,
    noise_c: float = 0.15,
    resolution_c: float = 0.1,
) -> tuple[HourlyData, Tensor]:
    """Hourly thermostat histories of the houses: (data, (B,) days). Each house gets its
    own weather (mean −8…10 °C), setpoints (21 °C by day, 16–19 °C by night), limits
    sized to its loss, history length (hours past it masked out) and sensor noise.

    Parameters
    ----------
    truth:
        (B,) true θ_state of the houses.
    seed:
        Seed of the weather, setpoints, limits, lengths and noise.
    min_days, max_days:
        Range of the history lengths, whole days (each drawn uniformly; the data hold
        ``max_days`` days plus one hour).
    noise_c:
        Standard deviation of the Gaussian sensor noise, °C.
    resolution_c:
        The readings are rounded to multiples of this, °C (0: not rounded).
    """
    B = truth.batch_size
    gen = torch.Generator().manual_seed(seed + 1)
    n = max_days * 24 + 1
    means = -8.0 + 18.0 * torch.rand(B, generator=gen, dtype=torch.float64)
    weather_rows = [
        random_weather(1, n, seed=seed * 1000 + b, mean_c=float(means[b])) for b in range(B)
    ]
    t_out = torch.cat([w.t_out_c for w in weather_rows])
    q_sol = torch.cat([w.q_sol_wm2 for w in weather_rows])
    hour = torch.arange(n) % 24
    night = 16.0 + 3.0 * torch.rand(B, 1, generator=gen, dtype=torch.float64)
    setpoint = torch.where(
        (hour >= 6) & (hour < 22), torch.tensor(21.0, dtype=torch.float64), night
    )
    # Heat-pump limit: the loss at 21 °C on the coldest hour, times 0.6–1.5 (electrical,
    # COP ~2.5), so some houses need the backup heater and some never do.
    loss_kw = (21.0 - t_out.amin(1)) / truth.R_out + (21.0 - truth.T_m) / truth.R_m
    scale = 0.6 + 0.9 * torch.rand(B, generator=gen, dtype=torch.float64)
    p_hp = (loss_kw.clamp_min(0.5) * scale / 2.5).clamp(0.5, 15.0)
    xs, us = [], []
    for b in range(B):
        one = truth.select([b])
        w = type(weather_rows[b])(t_out[b : b + 1], q_sol[b : b + 1])
        x, u = reactive_thermostat(
            one, w, setpoint[b : b + 1], x0_c=float(setpoint[b, 0]),
            p_hp_max_kw=float(p_hp[b]), p_bh_max_kw=float(2 * p_hp[b]),
        )  # fmt: skip
        xs.append(x[:, :n])
        us.append(u)
    x_all = torch.cat(xs)
    noisy = x_all + noise_c * torch.randn(x_all.shape, generator=gen, dtype=torch.float64)
    measured = torch.round(noisy / resolution_c) * resolution_c if resolution_c > 0 else noisy
    days = torch.randint(min_days, max_days + 1, (B,), generator=gen)
    mask = torch.arange(n)[None, :] <= (days * 24)[:, None]
    data = HourlyData.create(
        t_in_c=measured, t_out_c=t_out, q_sol_wm2=q_sol, u_kw=torch.cat(us), mask=mask
    )
    return data, days


def coverage_study(
    count: int, *, seed: int = 0, starts: int = 4, noise_c: float = 0.15
) -> tuple[CoverageResult, Identifiability]:
    """Draw, simulate, fit and check ``count`` houses (see the module docstring).

    Parameters
    ----------
    count:
        Number of houses B drawn (:func:`draw_houses`).
    seed:
        Seed of the houses and their histories.
    starts:
        Number of starts per house of the multi-start Levenberg–Marquardt fit
        (:func:`~controller.learning.sysid.fit_state_multistart`).
    noise_c:
        Standard deviation of the Gaussian sensor noise, °C.
    """
    truth = draw_houses(count, seed=seed)
    data, days = thermostat_histories(truth, seed=seed, noise_c=noise_c)
    cfg = SysIdConfig(optimizer="lm", epochs=30)
    fit = fit_state_multistart(data, cfg, starts=starts)
    ident = identifiability(fit.params, data, window_h=cfg.window_h)
    t = truth.stack()
    lo, hi = ident.ci_low, ident.ci_high
    assert lo is not None and hi is not None  # identifiability() always states them
    covered = (t >= lo) & (t <= hi)
    result = CoverageResult(
        truth=t, estimate=ident.values, ci_low=lo, ci_high=hi,
        covered=covered, identified=ident.identified, days=days,
    )  # fmt: skip
    return result, ident
