"""Savings against the previous controller, by calibrated simulation (IPMVP Option D).

The *baseline* is what the building's previous controller — the reactive PI thermostat
of :mod:`controller.sim.thermostat` on the same comfort targets — would have used on the same
weather. It is estimated from the learned model, calibrated to the metered data: an
unmodelled heat per clock hour makes the model reproduce the metered hours
(:func:`calibrate_heat`), the calibrated model runs in closed loop with the thermostat
(:func:`simulate_baseline`), and a 90 % band comes from members at ±1 standard error of
θ_state (:func:`parameter_members`) and the estimate's error on thermostat history
(:func:`history_error`, :func:`bill_sigma_usd`). Bills (:func:`figures`) are energy at the
hourly prices plus the demand price on each day's peak; discomfort is reported, never priced.

Derivations and details: docs/experiments.md, "The savings estimate, step by step".
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
from numpy.typing import NDArray

from controller.model.params import STATE_NAMES, ParamBounds, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel, discretise

if TYPE_CHECKING:  # the thermostat module imports the simulator (pandas, pvlib)
    from controller.sim.thermostat import ThermostatConfig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
Z_90 = 1.645  # two-sided 90 % normal quantile
METHOD = (
    "IPMVP Option D calibrated simulation: the learned model, calibrated hour by hour to "
    "the metered temperatures and powers, run in closed loop with a reactive PI thermostat "
    "on the same comfort targets and weather; band: 90 % from the parameters' standard "
    "errors and the model's error on the thermostat history"
)


class SavingsError(ValueError):
    """Inputs a savings estimate cannot use; the message says why."""


@dataclass(frozen=True)
class MeteredSteps:
    """N equal steps of one building, whole clock hours, in time order; arrays (N,).

    Attributes
    ----------
    t_in_c:
        Measured indoor temperature at each step's start, °C.
    t_out_c, q_sol_wm2:
        Outdoor temperature (°C) and global irradiance (W/m²) over each step.
    p_hp_kw, p_bh_kw:
        Metered heat-pump and backup electrical power over each step, kW.
    target_c:
        Comfort target in force over each step (schedule, hold or away), °C.
    away:
        Whether each step lies in an away period (one-sided discomfort).
    price_usd_per_kwh:
        Energy price over each step, $/kWh.
    day:
        Local calendar day of each step, any non-decreasing integer label (daily peaks).
    dt_h:
        Step length, hours (5 minutes: the thermostat's period).
    """

    t_in_c: FloatArray
    t_out_c: FloatArray
    q_sol_wm2: FloatArray
    p_hp_kw: FloatArray
    p_bh_kw: FloatArray
    target_c: FloatArray
    away: NDArray[np.bool_]
    price_usd_per_kwh: FloatArray
    day: IntArray
    dt_h: float = 5.0 / 60.0

    def __post_init__(self) -> None:
        n = self.t_in_c.shape[0]
        per_hour = round(1.0 / self.dt_h)
        if abs(per_hour * self.dt_h - 1.0) > 1e-9:
            raise SavingsError(f"dt_h: need a whole number of steps per hour, got {self.dt_h}")
        if n == 0 or n % per_hour:
            raise SavingsError(f"steps: need whole hours of {per_hour} steps, got {n}")
        for name in ("t_out_c", "q_sol_wm2", "p_hp_kw", "p_bh_kw", "target_c", "away",
                     "price_usd_per_kwh", "day"):  # fmt: skip
            if np.shape(getattr(self, name)) != (n,):
                raise SavingsError(f"{name}: need {n} values, one per step")
        finite = (self.t_in_c, self.t_out_c, self.q_sol_wm2, self.p_hp_kw, self.p_bh_kw)
        if not all(np.isfinite(a).all() for a in finite):
            raise SavingsError("steps: temperatures, irradiance and powers must be finite")

    @property
    def n_steps(self) -> int:
        """Number of steps N."""
        return int(self.t_in_c.shape[0])

    @property
    def per_hour(self) -> int:
        """Number of steps per clock hour."""
        return round(1.0 / self.dt_h)

    def hour(self) -> IntArray:
        """(N,) index of the clock hour holding each step."""
        return np.arange(self.n_steps, dtype=np.int64) // self.per_hour


@dataclass(frozen=True)
class Baseline:
    """The counterfactual thermostat run of M members (member 0: the learned θ_state).

    Attributes
    ----------
    p_hp_kw, p_bh_kw, t_in_c:
        (M, N) powers over each step (kW) and indoor temperature at each step's start (°C).
    q_kw:
        (M, H) calibrated unmodelled heat per hour, kW.
    members:
        (M,) labels: ``"nominal"``, then ``"C+"``, ``"C-"``, … for the perturbed members.
    """

    p_hp_kw: FloatArray
    p_bh_kw: FloatArray
    t_in_c: FloatArray
    q_kw: FloatArray
    members: tuple[str, ...]


def parameter_members(
    theta_state: dict[str, float],
    rel_se: dict[str, float | None] | None,
    bounds: ParamBounds | None = None,
) -> tuple[ThermalParams, tuple[str, ...]]:
    """θ_state and, for each parameter with a finite standard error, θ at ±1 SE (clipped to
    the bounds): M = 1 + 2·(parameters with an SE) members, batched as ThermalParams.

    ``rel_se`` is the identifiability's relative standard error per parameter, relative to
    :math:`\\max(|\\theta_j|, 1\\,\\%\\ \\text{of the bound range})` (see
    :mod:`controller.learning.identifiability`); None or missing: not quantified."""
    ranges = (bounds or ParamBounds()).ranges
    rows, labels = [dict(theta_state)], ["nominal"]
    for name in STATE_NAMES:
        rel = (rel_se or {}).get(name)
        if rel is None or not np.isfinite(rel) or rel <= 0:
            continue
        low, high = ranges[name]
        se = float(rel) * max(abs(theta_state[name]), 0.01 * (high - low))
        for sign, tag in ((1.0, "+"), (-1.0, "-")):
            value = float(np.clip(theta_state[name] + sign * se, low, high))
            rows.append({**theta_state, name: value})
            labels.append(name + tag)
    return ThermalParams.from_dicts(rows), tuple(labels)


def _boundary_temperatures(t_in_c: FloatArray, per_hour: int) -> FloatArray:
    """(H + 1,) smoothed measured temperature at each hour boundary (the last: the last
    reading, a step before the end)."""
    n = t_in_c.shape[0]
    padded = np.concatenate([[t_in_c[0]], t_in_c, [t_in_c[-1]]])
    smooth = (padded[:-2] + padded[1:-1] + padded[2:]) / 3.0  # (N,)
    starts = smooth[::per_hour]
    return np.concatenate([starts, [t_in_c[n - 1]]])


def _dynamics(
    steps: MeteredSteps, params: ThermalParams, cop: CopModel
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(M, N) A, (M, N, 2) Bu, (M, N) f and (M, N) g (°C per kW of heat into the air)."""
    m = int(params.C.shape[0])
    t_out = torch.as_tensor(np.broadcast_to(steps.t_out_c, (m, steps.n_steps)).copy())
    q_sol = torch.as_tensor(np.broadcast_to(steps.q_sol_wm2, (m, steps.n_steps)).copy())
    with torch.no_grad():
        lin = discretise(params, t_out.double(), q_sol.double(), steps.dt_h, cop)
    bu = lin.Bu.numpy()
    g = bu[..., 1] / params.eta.numpy()[:, None]  # the backup column is η·g
    return lin.A.numpy(), bu, lin.f.numpy(), g


def calibrate_heat(
    steps: MeteredSteps, params: ThermalParams, cop: CopModel = DEFAULT_COP
) -> FloatArray:
    """(M, H) unmodelled heat per hour (kW) that makes each member's model reproduce the
    metered hours (step 1 of docs/experiments.md, "The savings estimate, step by step");
    the last hour repeats the one before."""
    a, bu, f, g = _dynamics(steps, params, cop)
    m, per, n_h = a.shape[0], steps.per_hour, steps.n_steps // steps.per_hour
    u = np.stack([steps.p_hp_kw, steps.p_bh_kw], axis=-1)  # (N, 2)
    drive = np.einsum("mnc,nc->mn", bu, u) + f
    shape = (m, n_h, per)
    a_h, d_h, g_h = a.reshape(shape), drive.reshape(shape), g.reshape(shape)
    boundary = _boundary_temperatures(steps.t_in_c, per)
    t_pred = np.broadcast_to(boundary[:-1], (m, n_h)).copy()
    gain = np.zeros((m, n_h))
    for i in range(per):
        t_pred = a_h[..., i] * t_pred + d_h[..., i]
        gain = a_h[..., i] * gain + g_h[..., i]
    q = (boundary[None, 1:] - t_pred) / gain
    if n_h > 1:
        q[:, -1] = q[:, -2]  # the last boundary is a step short of the hour's end
    return q


def simulate_baseline(
    steps: MeteredSteps,
    params: ThermalParams,
    u_max_kw: tuple[float, float],
    cop: CopModel = DEFAULT_COP,
    config: ThermostatConfig | None = None,
    members: tuple[str, ...] | None = None,
) -> Baseline:
    """The counterfactual thermostat run of every member of ``params`` (M,) on ``steps``
    (steps 1 and 2 of docs/experiments.md, "The savings estimate, step by step").

    Parameters
    ----------
    steps:
        The building's metered steps (N,).
    params:
        (M,) θ_state of the members (member 0: the learned θ_state).
    u_max_kw:
        Heat-pump and backup-heater limits, kW.
    cop:
        COP model of the heat pump.
    config:
        The thermostat's options, its period equal to ``steps.dt_h``; defaults to
        :class:`~controller.sim.thermostat.ThermostatConfig` with that period.
    members:
        (M,) labels of the members (default: ``"nominal"``, then empty labels).
    """
    # Imported here: the daemon's API imports this module and must start without the
    # simulator's dependencies (pvlib), which the thermostat module pulls in.
    from controller.sim.thermostat import ThermostatConfig, ThermostatController

    cfg = config or ThermostatConfig(period_h=steps.dt_h)
    if abs(cfg.period_h - steps.dt_h) > 1e-9:
        raise SavingsError(f"thermostat period {cfg.period_h} h differs from dt_h {steps.dt_h}")
    q = calibrate_heat(steps, params, cop)
    a, bu, f, g = _dynamics(steps, params, cop)
    m, n = a.shape
    hour = steps.hour()
    drive = f + g * q[:, hour]
    limits = np.broadcast_to(np.asarray(u_max_kw, dtype=float), (m, 2)).copy()
    thermostat = ThermostatController(limits, cfg)
    t = np.full(m, _boundary_temperatures(steps.t_in_c, steps.per_hour)[0])
    p_hp, p_bh, temps = np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, m))
    # Step-major copies: each step reads contiguous rows.
    a_t, b_hp, b_bh = a.T.copy(), bu[..., 0].T.copy(), bu[..., 1].T.copy()
    drive_t, target = drive.T.copy(), steps.target_c.tolist()
    hp_max, bh_max = limits[:, 0], limits[:, 1]
    for k in range(n):
        temps[k] = t
        hp, bh = thermostat.act_on(t, target[k])
        hp, bh = np.minimum(hp, hp_max), np.minimum(bh, bh_max)  # act_on keeps them ≥ 0
        p_hp[k], p_bh[k] = hp, bh
        t = a_t[k] * t + b_hp[k] * hp + b_bh[k] * bh + drive_t[k]
    labels = members if members is not None else ("nominal",) + ("",) * (m - 1)
    return Baseline(p_hp.T.copy(), p_bh.T.copy(), temps.T.copy(), q, labels)


@dataclass(frozen=True)
class Figures:
    """A period's figures for M runs, arrays (M,): bill ($), energy and backup (kWh),
    discomfort (°C·h)."""

    bill_usd: FloatArray
    energy_kwh: FloatArray
    backup_kwh: FloatArray
    discomfort_degc_h: FloatArray


def figures(
    steps: MeteredSteps,
    p_hp_kw: FloatArray,
    p_bh_kw: FloatArray,
    t_in_c: FloatArray,
    mask: NDArray[np.bool_],
    w_d_usd_per_kw: float,
    comfort_band_c: float = 0.0,
) -> Figures:
    """Bill, energy, backup energy and discomfort over the steps in ``mask`` (N,) of runs
    with powers and temperatures (M, N) (docs/experiments.md, "The savings estimate, step by
    step"; whole hours in the mask).

    Parameters
    ----------
    steps:
        The building's metered steps (N,): prices, targets, away periods, days, step length.
    p_hp_kw, p_bh_kw:
        (M, N) heat-pump and backup electrical power over each step, kW ((N,): one run).
    t_in_c:
        (M, N) indoor temperature at each step's start, °C ((N,): one run).
    mask:
        (N,) bool: the steps counted, whole clock hours.
    w_d_usd_per_kw:
        Demand price, $/kW on each local calendar day's peak of hourly-mean power
        (0: no demand charge).
    comfort_band_c:
        Comfort band, °C: only the gap to the target beyond it is discomfort.
    """
    p_hp, p_bh, t_in = (np.atleast_2d(np.asarray(x, dtype=float)) for x in (p_hp_kw, p_bh_kw,
                                                                              t_in_c))  # fmt: skip
    m = p_hp.shape[0]
    if not mask.any():
        zero = np.zeros(m)
        return Figures(zero, zero.copy(), zero.copy(), zero.copy())
    dt = steps.dt_h
    p = p_hp[:, mask] + p_bh[:, mask]
    energy = p.sum(axis=1) * dt
    bill = (p * steps.price_usd_per_kwh[mask]).sum(axis=1) * dt
    hour = steps.hour()[mask]
    hours, index = np.unique(hour, return_inverse=True)
    counts = np.bincount(index).astype(float)

    def hourly(x: FloatArray) -> FloatArray:  # (M, n_hours) means
        return np.stack([np.bincount(index, weights=row) for row in x]) / counts

    if w_d_usd_per_kw > 0:
        mean_kw = hourly(p)
        first = np.searchsorted(hour, hours)
        _, day_index = np.unique(steps.day[mask][first], return_inverse=True)
        peaks = np.full((m, int(day_index.max()) + 1), -np.inf)
        for j in range(m):
            np.maximum.at(peaks[j], day_index, mean_kw[j])
        bill = bill + w_d_usd_per_kw * peaks.sum(axis=1)
    t_mean = hourly(t_in[:, mask])
    target = hourly(steps.target_c[mask][None])[0]
    away = hourly(steps.away[mask].astype(float)[None])[0] > 0.5
    gap = np.where(away, np.maximum(target - t_mean, 0.0), np.abs(t_mean - target))
    discomfort = np.maximum(gap - comfort_band_c, 0.0).sum(axis=1) * 1.0  # hours of 1 h
    return Figures(bill, energy, p_bh[:, mask].sum(axis=1) * dt, discomfort)


@dataclass(frozen=True)
class PredictionError:
    """The estimate's relative error on thermostat history: mean ``bias`` and day-to-day
    ``scatter`` of (estimated − metered)/metered daily bills over ``days`` days."""

    bias: float
    scatter: float
    days: int


def history_error(
    steps: MeteredSteps,
    baseline: Baseline,
    history: NDArray[np.bool_],
    w_d_usd_per_kw: float,
) -> PredictionError | None:
    """:class:`PredictionError` of the nominal member over the whole local days in
    ``history`` (N,: steps under the previous controller); None without such days.

    Parameters
    ----------
    steps:
        The building's metered steps (N,), thermostat history included.
    baseline:
        The counterfactual run on ``steps``; only its nominal member (0) is used.
    history:
        (N,) bool: the steps under the previous controller.
    w_d_usd_per_kw:
        Demand price, $/kW on each local calendar day's peak of hourly-mean power.
    """
    errors = []
    for day in np.unique(steps.day[history]):
        in_day = steps.day == day
        if not history[in_day].all() or in_day.sum() < 24 * steps.per_hour:
            continue
        metered = figures(steps, steps.p_hp_kw, steps.p_bh_kw, steps.t_in_c, in_day,
                          w_d_usd_per_kw).bill_usd[0]  # fmt: skip
        if metered <= 0:
            continue
        est = figures(steps, baseline.p_hp_kw[:1], baseline.p_bh_kw[:1], baseline.t_in_c[:1],
                      in_day, w_d_usd_per_kw).bill_usd[0]  # fmt: skip
        errors.append((est - metered) / metered)
    if not errors:
        return None
    e = np.asarray(errors)
    scatter = float(e.std(ddof=1)) if e.size > 1 else abs(float(e[0]))
    return PredictionError(bias=float(e.mean()), scatter=scatter, days=int(e.size))


def bill_sigma_usd(
    baseline_bill_usd: FloatArray,
    members: tuple[str, ...],
    days: float,
    error: PredictionError | None,
) -> float:
    """σ of a period's baseline bill ($) from the members' bills (M,) and the prediction
    error over a period of ``days`` days (step 3 of docs/experiments.md, "The savings
    estimate, step by step").

    Parameters
    ----------
    baseline_bill_usd:
        (M,) the period's baseline bill of each member, $ (member 0: nominal).
    members:
        (M,) labels of the members, as :func:`parameter_members` gives them.
    days:
        Length of the period, days.
    error:
        The estimate's error on thermostat history (None: none at hand, not included).
    """
    nominal = float(baseline_bill_usd[0])
    var = 0.0
    index = {label: i for i, label in enumerate(members)}
    for name in STATE_NAMES:
        if name + "+" in index and name + "-" in index:
            half = baseline_bill_usd[index[name + "+"]] - baseline_bill_usd[index[name + "-"]]
            var += float(half / 2.0) ** 2
    if error is not None:
        var += (error.bias**2 + error.scatter**2 / max(days, 1.0)) * nominal**2
    return float(np.sqrt(var))


def savings_pct_band(
    baseline_bill_usd: float, bill_usd: float, sigma_usd: float, z: float = Z_90
) -> tuple[float, float] | None:
    """[lo, hi] of 100·(B − A)/B for the baseline bill B ± z·σ (None when B ≤ 0 or
    B − z·σ ≤ 0).

    Parameters
    ----------
    baseline_bill_usd:
        The period's baseline bill B, $.
    bill_usd:
        The period's metered bill A, $.
    sigma_usd:
        σ of the baseline bill, $ (:func:`bill_sigma_usd`).
    z:
        Normal quantile of the band (default: the two-sided 90 % one).
    """
    low_b, high_b = baseline_bill_usd - z * sigma_usd, baseline_bill_usd + z * sigma_usd
    if baseline_bill_usd <= 0 or low_b <= 0:
        return None
    return (100.0 * (low_b - bill_usd) / low_b, 100.0 * (high_b - bill_usd) / high_b)
