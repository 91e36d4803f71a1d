"""The savings estimate of :mod:`controller.savings` for a simulated closed-loop run.

:func:`estimate_run` reads what the gateway posted during a run (noisy indoor readings,
weather, powers) and the targets, as the service reads its telemetry, and returns the
estimated baseline next to the run's own figures, so ``bldgctl simulate`` and
``bench/savings_accuracy.py`` can set it against the true thermostat run on the same
house and weather.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.kpis import CostWeights
from controller.model.thermal import DEFAULT_COP, CopModel
from controller.savings import (
    Figures,
    MeteredSteps,
    bill_sigma_usd,
    figures,
    parameter_members,
    savings_pct_band,
    simulate_baseline,
)
from controller.sim.closed_loop import ClosedLoopResult


@dataclass(frozen=True)
class RunEstimate:
    """The run's own figures, the estimated baseline's (nominal member) and the band."""

    actual: Figures
    baseline: Figures
    savings_pct: float
    savings_pct_band: tuple[float, float] | None


def steps_of_run(result: ClosedLoopResult, weights: CostWeights, house: int = 0) -> MeteredSteps:
    """One house's posted telemetry of a run as :class:`~controller.savings.MeteredSteps`
    (calendar days of the simulation clock; the run must cover whole hours)."""
    tel = result.telemetry
    starts = result.t_h[:-1]
    away = result.away[:-1] if result.away is not None else np.zeros(starts.shape, dtype=bool)
    return MeteredSteps(
        t_in_c=np.asarray(tel.t_in_c[house], dtype=float),
        t_out_c=np.asarray(tel.t_out_c[house], dtype=float),
        q_sol_wm2=np.asarray(tel.q_sol_wm2[house], dtype=float),
        p_hp_kw=np.asarray(tel.p_hp_kw[house], dtype=float),
        p_bh_kw=np.asarray(tel.p_bh_kw[house], dtype=float),
        target_c=np.asarray(result.target_c[:-1], dtype=float),
        away=np.asarray(away, dtype=bool),
        price_usd_per_kwh=weights.energy_price(starts),
        day=np.floor(starts / 24.0 + 1e-9).astype(np.int64),
        dt_h=result.dt_h,
    )


def estimate_run(
    result: ClosedLoopResult,
    weights: CostWeights,
    theta_state: dict[str, float],
    u_max_kw: tuple[float, float],
    rel_se: dict[str, float | None] | None = None,
    cop: CopModel = DEFAULT_COP,
    house: int = 0,
) -> RunEstimate:
    """The savings estimate of one house of ``result`` from the model ``theta_state`` (and
    its relative standard errors) against the run's metered bill.

    Parameters
    ----------
    result:
        The closed-loop run; its posted telemetry (5-minute steps, whole hours) is read.
    weights:
        The run's prices: the energy tariff ($/kWh) and the demand price w_d ($/kW).
    theta_state:
        The model's θ_state by name (units of :mod:`controller.model.params`).
    u_max_kw:
        Heat-pump and backup-heater limits, kW.
    rel_se:
        Relative standard error per parameter (see
        :func:`controller.savings.parameter_members`; None: the nominal member only, so a
        band of zero width).
    cop:
        COP model of the heat pump.
    house:
        Index of the house in ``result``.
    """
    steps = steps_of_run(result, weights, house)
    params, members = parameter_members(theta_state, rel_se)
    base = simulate_baseline(steps, params, u_max_kw, cop, members=members)
    everything = np.ones(steps.n_steps, dtype=bool)
    actual = figures(steps, steps.p_hp_kw, steps.p_bh_kw, steps.t_in_c, everything, weights.w_d)
    est = figures(steps, base.p_hp_kw, base.p_bh_kw, base.t_in_c, everything, weights.w_d)
    b, a = float(est.bill_usd[0]), float(actual.bill_usd[0])
    sigma = bill_sigma_usd(est.bill_usd, members, steps.n_steps * steps.dt_h / 24.0, None)
    nominal = Figures(*(np.asarray(getattr(est, f)[:1]) for f in Figures.__dataclass_fields__))
    pct = 100.0 * (b - a) / b if b > 0 else float("nan")
    return RunEstimate(actual, nominal, pct, savings_pct_band(b, a, sigma))
