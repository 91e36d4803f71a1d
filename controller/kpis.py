r"""Key performance indicators of a closed-loop run, and its cost in the units of Eq. 7.

Derivations and details: docs/model.md, "KPIs".
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:  # the simulator (pandas, pvlib) is no import of the daemon's KPIs
    from controller.sim.closed_loop import ClosedLoopResult

FloatArray = NDArray[np.float64]

COMFORT_ASSUMPTIONS: dict[str, Any] = {
    "model": "ASHRAE 55-2023 PMV/PPD (pythermalcomfort.models.pmv_ppd_ashrae)",
    "relative_humidity_pct": 50.0,
    "air_speed_m_s": 0.1,
    "metabolic_rate_met": 1.2,
    "clothing_clo": 1.0,
    "mean_radiant_temperature": "equal to the indoor air temperature",
}


@dataclass(frozen=True)
class CostWeights:
    """Prices of Eq. 7.

    Attributes
    ----------
    w_e:
        Energy price, $/kWh: one value, or an hourly series applied periodically from
        00:00 on 1 January — element ``floor(t_h) mod len(w_e)`` (24 values: a daily
        time-of-use tariff; 8760: a year of hourly prices).
    w_c:
        Thermal discomfort price, $/(°C·h).
    w_d:
        Peak-power price, $/kW, per calendar day's peak of hourly-mean power.
    """

    w_e: float | tuple[float, ...] = 0.15
    w_c: float = 0.2
    w_d: float = 0.8

    def __post_init__(self) -> None:
        w_e = np.atleast_1d(np.asarray(self.w_e, dtype=float))
        if w_e.ndim != 1 or w_e.size == 0 or not np.isfinite(w_e).all():
            raise ValueError("w_e: need a finite price or a non-empty series of prices")
        if not (np.isfinite([self.w_c, self.w_d]).all() and self.w_c >= 0 and self.w_d >= 0):
            raise ValueError(
                f"w_c, w_d: need finite non-negative prices, got {self.w_c}, {self.w_d}"
            )
        if w_e.size > 1:
            object.__setattr__(self, "w_e", tuple(float(v) for v in w_e))

    def energy_price(self, t_h: ArrayLike) -> FloatArray:
        """$/kWh at clock times ``t_h`` (hours since 00:00 on 1 January), any shape."""
        prices = np.atleast_1d(np.asarray(self.w_e, dtype=float))
        hour = np.floor(np.asarray(t_h, dtype=float) + 1e-9).astype(np.int64)
        return prices[np.mod(hour, prices.size)]

    def to_dict(self) -> dict[str, Any]:
        """The weights as JSON-ready values, keyed with their units."""
        w_e = self.w_e if isinstance(self.w_e, float | int) else list(self.w_e)
        return {"w_e_usd_per_kwh": w_e, "w_c_usd_per_degch": self.w_c, "w_d_usd_per_kw": self.w_d}


@dataclass(frozen=True)
class Kpis:
    """The KPIs of docs/model.md for one house."""

    energy_kwh: float
    hp_kwh: float
    backup_kwh: float
    discomfort_degch: float
    peak_kw: float
    daily_peak_sum_kw: float
    cost_usd: float
    energy_cost_usd: float
    discomfort_cost_usd: float
    peak_cost_usd: float
    ppd_mean: float
    ppd_max: float
    t_min_c: float
    t_max_c: float
    extra: dict[str, float] = field(default_factory=dict)

    def to_dict(self) -> dict[str, float]:
        """The KPIs as one flat mapping, the ``extra`` entries merged in."""
        out = asdict(self)
        out.update(out.pop("extra"))
        return out


def hourly_mean_power(t_h: FloatArray, p_kw: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Clock hours (N_h,) touched by steps starting at ``t_h`` (N,), and mean power there."""
    hour = np.floor(np.asarray(t_h) + 1e-9).astype(np.int64)
    hours, index = np.unique(hour, return_inverse=True)
    total = np.bincount(index, weights=p_kw)
    return hours.astype(float), total / np.bincount(index)


def daily_peaks(t_h: FloatArray, p_kw: FloatArray) -> FloatArray:
    """Each calendar day's peak of hourly-mean power (kW), days in order."""
    hours, mean_kw = hourly_mean_power(t_h, p_kw)
    _, day_index = np.unique(np.floor(hours / 24.0), return_inverse=True)
    peaks = np.full(int(day_index.max()) + 1, -np.inf)
    np.maximum.at(peaks, day_index, mean_kw)
    return peaks


def ppd_percent(t_in_c: ArrayLike) -> FloatArray:
    """PPD (%) of indoor air temperatures under :data:`COMFORT_ASSUMPTIONS`, vectorised."""
    # Imported here: it takes seconds, and the daemon must answer /action soon after a
    # restart; only KPI requests need it.
    from pythermalcomfort.models import pmv_ppd_ashrae

    t = np.asarray(t_in_c, dtype=float)
    result = pmv_ppd_ashrae(
        tdb=t,
        tr=t,
        vr=COMFORT_ASSUMPTIONS["air_speed_m_s"],
        rh=COMFORT_ASSUMPTIONS["relative_humidity_pct"],
        met=COMFORT_ASSUMPTIONS["metabolic_rate_met"],
        clo=COMFORT_ASSUMPTIONS["clothing_clo"],
        limit_inputs=False,
        round_output=False,
    )
    return np.asarray(result.ppd, dtype=float)


def discomfort_c(
    t_in_c: ArrayLike, target_c: ArrayLike, below_only: ArrayLike | None = None
) -> FloatArray:
    """Per-boundary discomfort, °C: |T − x_target|, or max(0, x_target − T) where
    ``below_only`` (away periods); arrays of one shape."""
    t, target = np.asarray(t_in_c, dtype=float), np.asarray(target_c, dtype=float)
    out = np.abs(t - target)
    if below_only is not None:
        out = np.where(np.asarray(below_only, dtype=bool), np.maximum(target - t, 0.0), out)
    return out


def kpis_from_series(
    t_h: FloatArray,
    t_in_c: FloatArray,
    target_c: FloatArray,
    p_hp_kw: FloatArray,
    p_bh_kw: FloatArray,
    dt_h: float,
    weights: CostWeights,
    below_only: ArrayLike | None = None,
) -> Kpis:
    """KPIs of one house from its step boundaries and the powers applied over each step.

    Parameters
    ----------
    t_h:
        (N+1,) step boundaries, hours.
    t_in_c, target_c:
        (N+1,) indoor temperature and comfort target at the boundaries, °C.
    p_hp_kw, p_bh_kw:
        (N,) heat-pump and backup-heater powers over each step, kW.
    dt_h:
        Step length, hours.
    weights:
        The Eq. 7 prices.
    below_only:
        Optional (N+1,) bool: boundaries in an away period (one-sided discomfort).

    Returns
    -------
    Kpis
        Energy, cost, discomfort and peak of the run.
    """
    t_h, t_in_c, target_c = (np.asarray(a, dtype=float) for a in (t_h, t_in_c, target_c))
    p_hp_kw, p_bh_kw = np.asarray(p_hp_kw, dtype=float), np.asarray(p_bh_kw, dtype=float)
    if not (t_h.shape == t_in_c.shape == target_c.shape == (p_hp_kw.shape[0] + 1,)):
        raise ValueError("kpis: need N+1 boundary values and N powers")
    if below_only is not None and np.shape(below_only) != t_h.shape:
        raise ValueError("kpis: below_only needs N+1 boundary flags")
    p_kw = p_hp_kw + p_bh_kw
    starts = t_h[:-1]
    after = t_in_c[1:]
    below = None if below_only is None else np.asarray(below_only, dtype=bool)[1:]
    discomfort = float(discomfort_c(after, target_c[1:], below).sum() * dt_h)
    energy_cost = float((weights.energy_price(starts) * p_kw).sum() * dt_h)
    peaks = daily_peaks(starts, p_kw)
    ppd = ppd_percent(after)
    return Kpis(
        energy_kwh=float(p_kw.sum() * dt_h),
        hp_kwh=float(p_hp_kw.sum() * dt_h),
        backup_kwh=float(p_bh_kw.sum() * dt_h),
        discomfort_degch=discomfort,
        peak_kw=float(peaks.max()),
        daily_peak_sum_kw=float(peaks.sum()),
        cost_usd=energy_cost + weights.w_c * discomfort + weights.w_d * float(peaks.sum()),
        energy_cost_usd=energy_cost,
        discomfort_cost_usd=weights.w_c * discomfort,
        peak_cost_usd=weights.w_d * float(peaks.sum()),
        ppd_mean=float(ppd.mean()),
        ppd_max=float(ppd.max()),
        t_min_c=float(after.min()),
        t_max_c=float(after.max()),
    )


def compute_kpis(result: ClosedLoopResult, weights: CostWeights, house: int = 0) -> Kpis:
    """KPIs of one house of a closed-loop run (true temperatures, not the noisy sensor);
    one-sided discomfort at the run's away boundaries (``result.away``)."""
    return kpis_from_series(
        result.t_h,
        result.t_in_c[house],
        result.target_c,
        result.p_hp_kw[house],
        result.p_bh_kw[house],
        result.dt_h,
        weights,
        below_only=result.away,
    )


def cumulative_cost(result: ClosedLoopResult, weights: CostWeights, house: int = 0) -> FloatArray:
    """(N+1,) running cost ($) at each step boundary; its last value is ``cost_usd``.

    The peak charge accrues when each clock hour ends: the day's peak so far is the
    maximum of the hourly means of its completed hours.
    """
    starts = result.t_h[:-1]
    p_kw = result.p_hp_kw[house] + result.p_bh_kw[house]
    dt = result.dt_h
    energy = np.cumsum(weights.energy_price(starts) * p_kw * dt)
    away = None if result.away is None else result.away[1:]
    discomfort = np.cumsum(discomfort_c(result.t_in_c[house, 1:], result.target_c[1:], away) * dt)
    hours, mean_kw = hourly_mean_power(starts, p_kw)
    hour_of_step = np.floor(starts + 1e-9)
    last_step = np.searchsorted(hour_of_step, hours, side="right") - 1  # where each hour ends
    peak_added = np.zeros_like(p_kw)
    day_peak: dict[int, float] = {}
    for h, mean, k in zip(hours, mean_kw, last_step, strict=True):
        day = int(h // 24)
        new_peak = max(day_peak.get(day, 0.0), float(mean))
        peak_added[k] = new_peak - day_peak.get(day, 0.0)
        day_peak[day] = new_peak
    total = energy + weights.w_c * discomfort + weights.w_d * np.cumsum(peak_added)
    return np.concatenate([[0.0], total])
