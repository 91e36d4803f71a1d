"""Accuracy of the savings estimate (controller.savings) against the true saving.

For each climate and start day, a batch of houses drawn inside the physical bounds
(:class:`controller.model.params.ParamBounds`; log-uniform in the part of them a 3 kW heat pump
with 6 kW backup can heat, with a second thermal mass, internal gains and sensor noise
the one-node model does not know) runs twice on the same weather: under the reactive
thermostat for ``--history-days`` + ``--days`` days (the truth of the baseline), and under
the MPC for the last ``--days`` days. The estimator sees only what a gateway posts during
the MPC run, the thermostat's own telemetry of the ``--history-days`` before (its error
there is the history bias it removes) and a model θ: the house's θ_state with a random
relative error (``--param-error``, default 10 %) standing in for a learned one, with that
error as its standard error. Reported per run: the true saving of the bill
(energy at ``w_e`` plus ``w_d`` per daily peak) and the estimate, with and without the
history-bias correction; then the mean absolute error (percentage points), goal ≤ 3.

    .venv/bin/python bench/savings_accuracy.py [--houses 3] [--days 7] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from controller.kpis import CostWeights
from controller.model.params import ParamBounds
from controller.savings import (
    MeteredSteps,
    bill_sigma_usd,
    figures,
    history_error,
    parameter_members,
    savings_pct_band,
    simulate_baseline,
)
from controller.sim.closed_loop import Environment, run_closed_loop
from controller.sim.controllers import build_controller
from controller.sim.house import example_house_path, house_from_dict
from controller.sim.savings import steps_of_run
from controller.sim.simulator import TrueHouse
from controller.sim.thermostat import ThermostatController
from controller.sim.weather import load_weather

WEATHER = Path("/work/shared/weather")
CLIMATES = {
    "greensboro": "greensboro",
    "stockholm": str(WEATHER / "SWE_Stockholm.Arlanda.024600_IWEC.epw"),
    "aurora-co": str(WEATHER / "USA_CO_Aurora-Buckley.Field.ANGB.724695_TMY3.epw"),
}
# Log-uniform ranges (within ParamBounds) a 3 kW heat pump with 6 kW backup can heat.
DRAW = {
    "C": (2.0, 8.0),
    "R_m": (0.8, 3.0),
    "R_out": (3.0, 8.0),
    "T_m": (18.0, 21.0),
    "alpha": (1.0, 5.0),
    "C_m": (10.0, 40.0),
}
WEIGHTS = CostWeights(w_e=0.15, w_c=0.2, w_d=0.8)


def draw_houses(n: int, seed: int) -> list[Any]:
    rng = np.random.default_rng(seed)
    base = json.loads(example_house_path().read_text())
    ranges = ParamBounds().ranges
    houses = []
    for k in range(n):
        theta = dict(base["theta_state"])
        for name in ("C", "R_m", "R_out", "T_m", "alpha"):
            lo, hi = DRAW[name]
            theta[name] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
            assert ranges[name][0] <= theta[name] <= ranges[name][1]
        sim = dict(base["simulator"])
        sim["C_m"] = float(np.exp(rng.uniform(*np.log(DRAW["C_m"]))))
        sim["internal_gains_kw"] = [
            float(g * rng.uniform(0.5, 1.5)) for g in sim["internal_gains_kw"]
        ]
        sim["seed"] = int(seed * 100 + k)
        houses.append(
            house_from_dict({**base, "name": f"h{k}", "theta_state": theta, "simulator": sim})
        )
    return houses


def run(
    climate: str,
    start_day: int,
    n: int,
    days: int,
    history_days: int,
    param_error: float,
    seed: int,
) -> list[dict[str, Any]]:
    houses = draw_houses(n, seed)
    truth = TrueHouse.from_houses(houses)
    env = Environment(load_weather(CLIMATES[climate]), houses[0].schedule)
    thermo = run_closed_loop(
        truth,
        env,
        ThermostatController(truth.u_max_kw),
        start_day - history_days,
        history_days + days,
        warmup_h=24,
    )
    mpc = run_closed_loop(
        truth,
        env,
        build_controller("mpc", houses, truth, env, WEIGHTS),
        start_day,
        days,
        warmup_h=24,
    )
    rng = np.random.default_rng(seed + 7)
    out = []
    for b, house in enumerate(houses):
        t_steps = steps_of_run(thermo, WEIGHTS, b)
        split = history_days * 24 * t_steps.per_hour
        hist = np.arange(t_steps.n_steps) < split
        true_base = figures(
            t_steps, t_steps.p_hp_kw, t_steps.p_bh_kw, t_steps.t_in_c, ~hist, WEIGHTS.w_d
        ).bill_usd[0]
        m_steps = steps_of_run(mpc, WEIGHTS, b)
        everything = np.ones(m_steps.n_steps, dtype=bool)
        actual = figures(
            m_steps, m_steps.p_hp_kw, m_steps.p_bh_kw, m_steps.t_in_c, everything, WEIGHTS.w_d
        ).bill_usd[0]
        theta = {k: float(v) for k, v in house.theta_state.items()}
        ranges = ParamBounds().ranges
        for name in ("C", "R_m", "R_out", "T_m", "alpha"):
            theta[name] = float(
                np.clip(theta[name] * (1 + param_error * rng.standard_normal()), *ranges[name])
            )
        rel = {name: param_error for name in ("C", "R_m", "R_out", "alpha")}
        params, members = parameter_members(theta, rel)
        u_max = (house.p_hp_max_kw, house.p_bh_max_kw)
        started = time.perf_counter()
        base = simulate_baseline(m_steps, params, u_max, members=members)
        est_m = figures(m_steps, base.p_hp_kw, base.p_bh_kw, base.t_in_c, everything, WEIGHTS.w_d)
        h_steps = steps_of_run(thermo, WEIGHTS, b)
        h_only = MeteredSteps(
            **{
                k: getattr(h_steps, k)[:split]
                for k in (
                    "t_in_c",
                    "t_out_c",
                    "q_sol_wm2",
                    "p_hp_kw",
                    "p_bh_kw",
                    "target_c",
                    "away",
                    "price_usd_per_kwh",
                    "day",
                )
            },
            dt_h=h_steps.dt_h,
        )
        h_base = simulate_baseline(h_only, params, u_max, members=members)
        keep = np.ones(h_only.n_steps, dtype=bool)
        keep[: 6 * h_only.per_hour] = False
        error = history_error(h_only, h_base, keep, WEIGHTS.w_d)
        wall = time.perf_counter() - started
        raw_b = float(est_m.bill_usd[0])
        corrected_b = raw_b / (1 + error.bias) if error is not None else raw_b
        sigma = bill_sigma_usd(
            est_m.bill_usd / (1 + (error.bias if error else 0.0)), members, days, error
        )
        band = savings_pct_band(corrected_b, actual, sigma)
        true_pct = 100 * (true_base - actual) / true_base
        out.append(
            {
                "climate": climate,
                "start_day": start_day,
                "house": house.name,
                "true_baseline_usd": true_base,
                "actual_usd": actual,
                "estimated_baseline_usd": corrected_b,
                "raw_baseline_usd": raw_b,
                "true_pct": true_pct,
                "est_pct": 100 * (corrected_b - actual) / corrected_b,
                "raw_pct": 100 * (raw_b - actual) / raw_b,
                "band": band,
                "history_bias_pct": None if error is None else 100 * error.bias,
                "estimate_s": wall,
            }
        )
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--houses", type=int, default=3)
    parser.add_argument("--days", type=int, default=7)
    parser.add_argument("--history-days", type=int, default=4)
    parser.add_argument("--start-days", default="20,330", help="Comma-separated days.")
    parser.add_argument("--climates", default=",".join(CLIMATES))
    parser.add_argument("--param-error", type=float, default=0.10)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)
    rows: list[dict[str, Any]] = []
    for i, climate in enumerate(args.climates.split(",")):
        for j, day in enumerate(int(d) for d in args.start_days.split(",")):
            rows += run(
                climate,
                day,
                args.houses,
                args.days,
                args.history_days,
                args.param_error,
                args.seed + 10 * i + j,
            )
    print(
        f"{'climate':<11} {'day':>4} {'house':<5} {'true %':>7} {'est %':>7} {'raw %':>7} "
        f"{'band %':>15} {'hist bias %':>11}"
    )
    for r in rows:
        band = "" if r["band"] is None else f"[{r['band'][0]:.1f}, {r['band'][1]:.1f}]"
        bias = "" if r["history_bias_pct"] is None else f"{r['history_bias_pct']:.1f}"
        print(
            f"{r['climate']:<11} {r['start_day']:>4} {r['house']:<5} {r['true_pct']:7.1f} "
            f"{r['est_pct']:7.1f} {r['raw_pct']:7.1f} {band:>15} {bias:>11}"
        )
    err = np.array([abs(r["est_pct"] - r["true_pct"]) for r in rows])
    raw = np.array([abs(r["raw_pct"] - r["true_pct"]) for r in rows])
    inside = np.mean(
        [r["band"] is not None and r["band"][0] <= r["true_pct"] <= r["band"][1] for r in rows]
    )
    summary = {
        "runs": len(rows),
        "mae_pp": float(err.mean()),
        "max_pp": float(err.max()),
        "mae_raw_pp": float(raw.mean()),
        "max_raw_pp": float(raw.max()),
        "band_coverage": float(inside),
        "estimate_s_median": float(np.median([r["estimate_s"] for r in rows])),
    }
    print(
        f"\n{len(rows)} runs: MAE {summary['mae_pp']:.2f} pp (max {summary['max_pp']:.2f}) "
        f"with the history-bias correction, {summary['mae_raw_pp']:.2f} pp (max "
        f"{summary['max_raw_pp']:.2f}) without; true saving inside the 90 % band in "
        f"{100 * inside:.0f} % of runs; goal MAE ≤ 3 pp: "
        f"{'met' if summary['mae_pp'] <= 3 else 'NOT met'}"
    )
    if args.json:
        args.json.write_text(json.dumps({"summary": summary, "runs": rows}, indent=1))
    return 0 if summary["mae_pp"] <= 3 else 1


if __name__ == "__main__":
    sys.exit(main())
