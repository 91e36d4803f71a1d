"""θ_cost for the simulator's MPC, calibrated to the tariff and weights of the run.

``bldgctl simulate --controller mpc`` plans with the house's θ_state; without a θ_cost in
the house file (or ``--theta-cost``) it calibrates one against Eq. 7 with the run's own
prices, the way the service calibrates a building against its configured prices
(:func:`controller.learning.initial_calibration`, Appendix B.2): energy-only tariffs
(w_d = 0), time-of-use prices and the demand charge each get their own θ_cost. The
calibration runs on 24-hour problems from the days before the controller's first hour,
with the tariff's mean energy price; the candidates (the starts, their calibrated θ_cost
and scaled variants of the best) are then scored by running the MPC in closed loop on the
model (:func:`closed_loop_reward`), and the best-scoring one per house is kept.

Derivations and details: docs/simulation.md, "θ_cost for the simulator's MPC".
"""

from __future__ import annotations

import numpy as np
import torch

from controller.kpis import CostWeights
from controller.learning import (
    InitialCalibrationConfig,
    PlanningProblems,
    RewardWeights,
    initial_calibration,
    initial_cost_guess,
)
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import CopModel
from controller.sim.closed_loop import Environment

HOURS_PER_YEAR = 8760.0


def calibration_problem_starts(t_h: float, windows: int, stride_h: int) -> list[float]:
    """Start hours of the problems: the ``windows`` days (every ``stride_h`` h) before
    ``t_h``, or after it when fewer than that lie between the year's start and ``t_h``."""
    span = (windows - 1) * stride_h + 24
    first = t_h - span if t_h - span >= 0 else t_h
    return [first + i * stride_h for i in range(windows)]


def calibrate_sim_cost(
    params: ThermalParams,
    env: Environment,
    weights: CostWeights,
    u_max_kw: torch.Tensor,
    t_h: float,
    cop: CopModel,
    starts: list[CostParams],
    *,
    windows: int = 8,
    stride_h: int = 12,
    score_h: int = 48,
    config: InitialCalibrationConfig | None = None,
) -> CostParams:
    """θ_cost (B,) calibrated against Eq. 7 with ``weights`` for houses ``params`` (B,).

    Parameters
    ----------
    params:
        θ_state (B,), the model the MPC plans with.
    env:
        Weather and comfort schedule.
    weights:
        The run's prices: w_c ($/°C/h), w_d ($/kW) and the energy tariff w_e ($/kWh, flat
        or hourly).
    u_max_kw:
        (B, 2) equipment limits, kW.
    t_h:
        Clock time of the controller's first hour, h.
    cop:
        COP model.
    starts:
        Candidate starting θ_cost (each (B,)) besides :func:`initial_cost_guess`.
    windows, stride_h, score_h, config:
        Problems per house, their spacing (h), the hours of the closed-loop scoring from
        the first problem's start, and the calibration's options.
    """
    B = params.batch_size
    hours = calibration_problem_starts(t_h, windows, stride_h)
    fc = [env.hourly_forecast(h, 24) for h in hours]
    x0 = [float(env.schedule.at_hours(np.array([h]))[0]) for h in hours]
    prices = np.concatenate([weights.energy_price(h + np.arange(24.0)) for h in hours])
    reward = RewardWeights(w_c=weights.w_c, w_e=float(np.mean(prices)), w_d=weights.w_d)

    def rows(values: list[np.ndarray] | list[float]) -> torch.Tensor:
        one = torch.as_tensor(np.asarray(values, dtype=float), dtype=torch.float64)
        return one.repeat(B, *([1] * (one.ndim - 1)))

    u_max = torch.as_tensor(u_max_kw, dtype=torch.float64)
    problems = PlanningProblems(
        building=torch.arange(B).repeat_interleave(len(hours)),
        x0_c=rows(x0),
        t_out_c=rows([f.t_out_c for f in fc]),
        q_sol_wm2=rows([f.q_sol_wm2 for f in fc]),
        x_target_c=rows([f.x_target_c for f in fc]),
        u_min_kw=torch.zeros(B * len(hours), 2, dtype=torch.float64),
        u_max_kw=u_max.repeat_interleave(len(hours), 0),
    )
    begin = [initial_cost_guess(reward, u_max), *starts]
    runs = [initial_calibration(params, problems, reward, c, config, cop=cop) for c in begin]
    best = torch.stack([r.reward_best for r in runs]).argmax(0)  # (B,)
    calibrated = torch.stack([r.cost.stack() for r in runs])  # (S, B, 3)
    top = calibrated[best, torch.arange(B)]  # (B, 3)
    candidates = [c.stack().to(torch.float64) for c in begin] + list(calibrated.unbind(0))
    for column, factors in ((0, (0.3, 3.0)), (2, (3.0, 10.0))):
        for f in factors:
            scaled = top.clone()
            scaled[:, column] *= f
            candidates.append(scaled)
    stacked = torch.stack(candidates)  # (K, B, 3)
    score = closed_loop_reward(params, stacked, env, weights, u_max, hours[0], score_h, cop)
    pick = score.argmax(0)
    return CostParams(*stacked[pick, torch.arange(B)].unbind(1))


def closed_loop_reward(
    params: ThermalParams,
    costs: torch.Tensor,
    env: Environment,
    weights: CostWeights,
    u_max_kw: torch.Tensor,
    t0_h: float,
    hours: int,
    cop: CopModel,
) -> torch.Tensor:
    r"""(K, B) Eq. 7 reward ($) of the MPC with each of K θ_cost in closed loop on the model.

    Every hour from ``t0_h`` for ``hours`` hours, the house (B,) plans 24 hours with
    θ_state ``params`` and θ_cost ``costs[k]`` ((K, B, 3): O, R1, R2) through the agent's
    hourly problem (the tariff's κ included), applies the first hour and moves to the
    model's predicted temperature; it starts at the comfort target. The reward sums
    energy (hourly price), discomfort and each day's peak (w_d per kW of the day's max).

    Parameters
    ----------
    params:
        θ_state (B,), the model the MPC plans with and the house it runs on.
    costs:
        (K, B, 3) candidate θ_cost (O, R1, R2).
    env:
        Weather and comfort schedule.
    weights:
        The run's prices: w_c ($/°C/h), w_d ($/kW) and the energy tariff w_e ($/kWh, flat
        or hourly).
    u_max_kw:
        (B, 2) equipment limits, kW.
    t0_h:
        Clock time of the first closed-loop hour, h.
    hours:
        Number of closed-loop hours scored.
    cop:
        COP model.
    """
    from controller.agent import hourly as agent
    from controller.learning import CalibrationState

    K, B = costs.shape[:2]
    flat = costs.reshape(K * B, 3)
    rep = ThermalParams.from_tensor(params.stack().to(torch.float64).repeat(K, 1))
    model = agent.AgentModel(rep, CalibrationState.start(CostParams(*flat.unbind(1))))
    u_max = torch.as_tensor(u_max_kw, dtype=torch.float64).repeat(K, 1)
    start_c = float(env.schedule.at_hours(np.array([t0_h]))[0])
    x = torch.full((K * B,), start_c, dtype=torch.float64)
    xs, us, targets, prices = [], [], [], []
    u_prev: torch.Tensor | None = None

    def rows(values: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(values, dtype=float)).repeat(K * B, 1)

    with torch.no_grad():
        for h in range(hours):
            t = t0_h + h
            fc = env.hourly_forecast(t, 24)
            price = weights.energy_price(t + np.arange(24.0))
            problem = agent.hour_problem(
                x, rows(fc.t_out_c), rows(fc.q_sol_wm2), rows(fc.x_target_c), u_max,
                price_usd_per_kwh=rows(price),
                w_c=torch.full((K * B,), weights.w_c, dtype=torch.float64),
                w_d=torch.full((K * B,), weights.w_d, dtype=torch.float64),
            )  # fmt: skip
            u_init = None if u_prev is None else torch.cat([u_prev[:, 1:], u_prev[:, -1:]], 1)
            plan = agent.plan(model, problem, u_init=u_init, cop=cop)
            u_prev = plan.u_kw
            x = plan.x_c[:, 0]
            xs.append(x)
            us.append(plan.u_kw[:, 0])
            targets.append(float(fc.x_target_c[0]))
            prices.append(float(price[0]))
    x_all = torch.stack(xs, 1)  # (K·B, N)
    u_all = torch.stack(us, 1)  # (K·B, N, 2)
    target = torch.tensor(targets, dtype=torch.float64)
    price_all = torch.tensor(prices, dtype=torch.float64)
    total = u_all.sum(-1)
    energy = (total * price_all).sum(1)
    discomfort = weights.w_c * (x_all - target).abs().sum(1)
    days = [total[:, d : d + 24].amax(1) for d in range(0, hours, 24)]
    peak = weights.w_d * torch.stack(days, 1).sum(1)
    return -(energy + discomfort + peak).reshape(K, B)
