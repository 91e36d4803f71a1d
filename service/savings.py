"""The savings report of a building: its metered bill per local day or month against the
estimated baseline of :mod:`controller.savings` (``GET /v1/buildings/{id}/savings``).

bldgctl *took over* at the first hour it served an MPC plan (the first ``plans`` row with
``source = 'mpc'``): before that, ``/action`` served the comfort schedule and the house ran
as under its previous controller, so those hours are *baseline history* — reported as
metered, never mixed into the savings — and the last :data:`HISTORY_DAYS` whole days of
them measure the estimate's error (:func:`controller.savings.history_error`). Its mean is
removed from the baseline bill (``bias_corrected``) and both it and the scatter widen the
band.

The telemetry is put on a 5-minute grid aligned to the hour (the mean of the readings in
each 5 minutes); a slot with none takes its temperatures by linear interpolation and the
powers of the slot before, and each period says which share of its slots had readings
(``coverage``). Prices are the posted hourly prices, else the flat ``w_e``; the demand
charge is ``w_d`` per local day's peak hourly-mean kW where ``w_d > 0``.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, date, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from controller.model.params import ThermalParams
from controller.savings import (
    METHOD,
    Baseline,
    Figures,
    MeteredSteps,
    PredictionError,
    bill_sigma_usd,
    figures,
    history_error,
    parameter_members,
    savings_pct_band,
    simulate_baseline,
)
from controller.units import HOUR_S
from service.core.timeutil import iso
from service.db.models import Building, ParamVersion, Plan
from service.repo.home import hourly_prices, overrides
from service.repo.params import latest_param_version
from service.repo.telemetry import get_samples
from service.schedule import schedule_table_c

STEP_S = 300
HISTORY_DAYS = 7
WARMUP_S = 6 * HOUR_S  # the counterfactual starts this long before the first controlled hour


class SavingsUnavailableError(Exception):
    """No estimate can be made (no learned model yet); the message says why."""


def takeover_ts(session: Session, building_id: str) -> int | None:
    """The first hour bldgctl served an MPC plan, or None."""
    value = session.scalar(
        select(func.min(Plan.hour_ts)).where(Plan.building_id == building_id, Plan.source == "mpc")
    )
    return None if value is None else int(value)


def local_periods(tz: str, start_ts: int, end_ts: int, period: str) -> list[tuple[int, int]]:
    """Local calendar days or months (``period``) in zone ``tz`` that overlap
    [start_ts, end_ts), as (start, end) epoch seconds."""
    zone = ZoneInfo(tz)
    first = datetime.fromtimestamp(start_ts, UTC).astimezone(zone).date()
    if period == "month":
        first = first.replace(day=1)
    out: list[tuple[int, int]] = []
    day = first
    while True:
        nxt = _next(day, period)
        a = int(datetime.combine(day, datetime.min.time(), zone).timestamp())
        b = int(datetime.combine(nxt, datetime.min.time(), zone).timestamp())
        if a >= end_ts:
            return out
        out.append((a, b))
        day = nxt


def _next(day: date, period: str) -> date:
    if period == "month":
        return date(day.year + day.month // 12, day.month % 12 + 1, 1)
    return day + timedelta(days=1)


@dataclass(frozen=True)
class Grid:
    """A building's 5-minute grid over [start_ts, end_ts) (whole hours)."""

    steps: MeteredSteps
    ts: NDArray[np.int64]
    observed: NDArray[np.bool_]


def metered_grid(session: Session, building: Building, start_ts: int, end_ts: int) -> Grid | None:
    """The 5-minute grid of the module docstring (None: no reading in the window)."""
    start_ts, end_ts = start_ts // HOUR_S * HOUR_S, -(-end_ts // HOUR_S) * HOUR_S
    n = (end_ts - start_ts) // STEP_S
    rows = get_samples(session, building_id=building.id, start_ts=start_ts, end_ts=end_ts)
    if not rows or n == 0:
        return None
    data = np.asarray([r[:6] for r in rows], dtype=float)
    slot = ((data[:, 0].astype(np.int64) - start_ts) // STEP_S).astype(np.int64)
    counts = np.bincount(slot, minlength=n).astype(float)
    observed = counts > 0
    cols = []
    for j in range(1, 6):
        mean = np.bincount(slot, weights=data[:, j], minlength=n) / np.where(observed, counts, 1)
        cols.append(np.where(observed, mean, np.nan))
    x = np.arange(n)
    for j in (0, 1, 2):  # temperatures and irradiance: interpolated
        cols[j] = np.interp(x, x[observed], cols[j][observed])
    for j in (3, 4):  # powers: the slot before (0 before the first reading)
        idx = np.where(observed, x, 0)
        np.maximum.accumulate(idx, out=idx)
        cols[j] = np.where(x >= x[observed][0], cols[j][idx], 0.0)
    ts = start_ts + STEP_S * x.astype(np.int64)
    zone = ZoneInfo(building.timezone)
    hours = ts[::12]
    local = [datetime.fromtimestamp(int(t), UTC).astimezone(zone) for t in hours.tolist()]
    table = schedule_table_c(building.comfort_schedule_c)
    schedule = np.asarray([table[d.weekday(), d.hour] for d in local]).repeat(12)
    ov = overrides(session, building_id=building.id, start_ts=start_ts, end_ts=end_ts)
    target, source = ov.targets(ts, schedule)
    prices, _ = hourly_prices(session, building=building, start_ts=start_ts,
                              hours=(end_ts - start_ts) // HOUR_S)  # fmt: skip
    day = np.asarray([d.toordinal() for d in (x.date() for x in local)], dtype=np.int64)
    steps = MeteredSteps(
        t_in_c=cols[0], t_out_c=cols[1], q_sol_wm2=cols[2], p_hp_kw=cols[3], p_bh_kw=cols[4],
        target_c=target, away=np.asarray(source) == "away",
        price_usd_per_kwh=np.repeat(prices, 12), day=day.repeat(12), dt_h=STEP_S / HOUR_S,
    )  # fmt: skip
    return Grid(steps, ts, observed)


def _rel_se(version: ParamVersion) -> dict[str, float | None]:
    ident = version.identifiability or {}
    out: dict[str, float | None] = {}
    for name, entry in ident.items():
        if isinstance(entry, dict) and "rel_se" in entry:
            out[name] = entry["rel_se"]
    return out


def _figures_json(f: Figures, j: int = 0) -> dict[str, float]:
    return {
        "bill_usd": round(float(f.bill_usd[j]), 2),
        "energy_kwh": round(float(f.energy_kwh[j]), 2),
        "backup_kwh": round(float(f.backup_kwh[j]), 2),
        "discomfort_degc_h": round(float(f.discomfort_degc_h[j]), 2),
    }


def savings_report(
    session: Session, building: Building, start_ts: int, end_ts: int, period: str
) -> dict[str, Any]:
    """The response body of ``GET …/savings`` (see :mod:`service.api.routers.savings`)."""
    version = latest_param_version(session, building_id=building.id)
    if version is None:
        raise SavingsUnavailableError("no learned model yet: it comes with the first plan")
    taken = takeover_ts(session, building.id)
    periods = local_periods(building.timezone, start_ts, end_ts, period)
    w_d, band = float(building.w_d), float(building.comfort_band_c or 0.0)
    params, members = parameter_members(dict(version.theta_state), _rel_se(version))
    u_max = (float(building.p_hp_max_kw), float(building.p_bh_max_kw))
    lo, hi = periods[0][0], min(periods[-1][1], end_ts)
    # The counterfactual starts WARMUP_S before the first controlled hour of the window.
    first = lo if taken is None else min(lo, max(lo, taken) - WARMUP_S)
    grid = metered_grid(session, building, first, hi)
    error: PredictionError | None = None
    base: Baseline | None = None
    if grid is not None and taken is not None and taken < hi:
        error = _history_error(session, building, taken, dict(version.theta_state), u_max, w_d)
        sim_from = int(np.searchsorted(grid.ts, max(lo, taken) - WARMUP_S))
        sim_from = max(0, sim_from // 12 * 12)
        base = simulate_baseline(_tail(grid.steps, sim_from), params, u_max, members=members)
    factor = 1.0 / (1.0 + error.bias) if error is not None else 1.0
    out_periods = []
    controlled_all = np.zeros(0, dtype=bool)
    if grid is not None:
        controlled_all = (grid.ts >= (taken if taken is not None else 2**62)) & (grid.ts < hi)
    for a, b in periods:
        row: dict[str, Any] = {"start": _iso_local(a, building.timezone),
                               "end": _iso_local(b, building.timezone)}  # fmt: skip
        if grid is None:
            in_p = np.zeros(0, dtype=bool)
        else:
            in_p = (grid.ts >= a) & (grid.ts < b) & (grid.ts < hi)
        ctrl = controlled_all & in_p if grid is not None else in_p
        if not in_p.any():
            phase = "controlled" if taken is not None and a >= taken else "baseline_history"
        else:
            phase = ("controlled" if ctrl[in_p].all() else
                     "baseline_history" if not ctrl.any() else "mixed")  # fmt: skip
        row["phase"] = phase
        row["coverage"] = (
            round(float(grid.observed[in_p].mean()), 3) if grid is not None and in_p.any() else 0.0
        )
        if grid is None or not in_p.any():
            row.update(_figures_json(Figures(*(np.zeros(1),) * 4)))
        else:
            s = grid.steps
            row.update(_figures_json(figures(s, s.p_hp_kw, s.p_bh_kw, s.t_in_c, in_p, w_d, band)))
        row.update(_baseline_fields(grid, base, members, error, factor, in_p, ctrl, w_d, band,
                                    row["bill_usd"]))  # fmt: skip
        out_periods.append(row)
    totals = {"start": out_periods[0]["start"], "end": out_periods[-1]["end"]}
    if grid is not None and controlled_all.any():
        s = grid.steps
        totals.update(
            _figures_json(figures(s, s.p_hp_kw, s.p_bh_kw, s.t_in_c, controlled_all, w_d, band))
        )
        totals.update(_baseline_fields(grid, base, members, error, factor, controlled_all,
                                       controlled_all, w_d, band, totals["bill_usd"]))  # fmt: skip
    else:
        totals.update(_figures_json(Figures(*(np.zeros(1),) * 4)))
        totals.update({"baseline": None, "savings_usd": None, "savings_pct": None,
                       "savings_pct_band": None})  # fmt: skip
    return {
        "building_id": building.id,
        "period": period,
        "currency": "USD",
        "method": METHOD,
        "took_over_at": None if taken is None else iso(taken),
        "param_version": version.version,
        "bias_corrected": error is not None,
        "history_error": None if error is None else {
            "bias_pct": round(100 * error.bias, 2), "scatter_pct": round(100 * error.scatter, 2),
            "days": error.days},
        "periods": out_periods,
        "totals": totals,
    }  # fmt: skip


def _tail(steps: MeteredSteps, start: int) -> MeteredSteps:
    names = ("t_in_c", "t_out_c", "q_sol_wm2", "p_hp_kw", "p_bh_kw", "target_c", "away",
             "price_usd_per_kwh", "day")  # fmt: skip
    return MeteredSteps(**{n: getattr(steps, n)[start:] for n in names}, dt_h=steps.dt_h)


def _history_error(
    session: Session,
    building: Building,
    taken: int,
    theta_state: dict[str, float],
    u_max: tuple[float, float],
    w_d: float,
) -> PredictionError | None:
    grid = metered_grid(session, building, taken - HISTORY_DAYS * 24 * HOUR_S, taken)
    if grid is None:
        return None
    base = simulate_baseline(grid.steps, ThermalParams.from_dicts([theta_state]), u_max)
    keep = np.ones(grid.steps.n_steps, dtype=bool)
    keep[: WARMUP_S // STEP_S] = False  # the counterfactual settles first
    return history_error(grid.steps, base, keep, w_d)


def _baseline_fields(
    grid: Grid | None,
    base: Baseline | None,
    members: tuple[str, ...],
    error: PredictionError | None,
    factor: float,
    in_p: NDArray[np.bool_],
    ctrl: NDArray[np.bool_],
    w_d: float,
    band: float,
    bill_usd: float,
) -> dict[str, Any]:
    none = {"baseline": None, "savings_usd": None, "savings_pct": None, "savings_pct_band": None}
    if grid is None or base is None or not ctrl.any():
        return none
    s = grid.steps
    n_sim = base.p_hp_kw.shape[1]
    off = s.n_steps - n_sim
    m = base.p_hp_kw.shape[0]

    def merged(actual: NDArray[np.float64], sim: NDArray[np.float64]) -> NDArray[np.float64]:
        full = np.broadcast_to(actual, (m, s.n_steps)).copy()
        full[:, off:] = np.where(ctrl[off:], sim, full[:, off:])
        return full

    f = figures(s, merged(s.p_hp_kw, base.p_hp_kw), merged(s.p_bh_kw, base.p_bh_kw),
                merged(s.t_in_c, base.t_in_c), in_p, w_d, band)  # fmt: skip
    # The history bias applies to the estimated (controlled) part of the bill only.
    f_ctrl = figures(s, merged(s.p_hp_kw, base.p_hp_kw), merged(s.p_bh_kw, base.p_bh_kw),
                     merged(s.t_in_c, base.t_in_c), ctrl & in_p, w_d, band)  # fmt: skip
    est_bill = f.bill_usd - f_ctrl.bill_usd * (1.0 - factor)
    days = float(ctrl[in_p].sum()) * s.dt_h / 24.0
    sigma = bill_sigma_usd(f_ctrl.bill_usd * factor, members, days, error)
    baseline = _figures_json(f)
    baseline["bill_usd"] = round(float(est_bill[0]), 2)
    savings = float(est_bill[0]) - bill_usd
    pct = 100.0 * savings / float(est_bill[0]) if est_bill[0] > 0 else None
    # No standard errors and no history to check against: no band, rather than a point.
    pct_band = savings_pct_band(float(est_bill[0]), bill_usd, sigma) if sigma > 0 else None
    return {
        "baseline": baseline,
        "savings_usd": round(savings, 2),
        "savings_pct": None if pct is None else round(pct, 2),
        "savings_pct_band": None if pct_band is None else [round(v, 2) for v in pct_band],
    }


def _iso_local(ts: int, tz: str) -> str:
    return datetime.fromtimestamp(ts, UTC).astimezone(ZoneInfo(tz)).isoformat()
