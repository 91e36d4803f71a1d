"""Planning problems for calibration, the Eq. 7 prices, and the reward of a plan.

A calibration step plans P problems at once (several start states and forecast days per
building, batched as the MPC batch) and scores each plan with the Eq. 7 reward
(:func:`problem_reward`, shared with :mod:`controller.learning.shaping`). Problems that
carry away steps (a home's hourly problem, :class:`controller.agent.problem.HourProblem`)
are planned and scored one-sidedly there, as the home's plan is
(:mod:`controller.learning.away`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TypeVar

import torch
from torch import Tensor

from controller.learning.away import away_steps_of, plan_tracking
from controller.learning.errors import LearningError
from controller.learning.problems import PlanningProblems
from controller.learning.windows import per_building_mean
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel
from controller.mpc import MpcConvergenceError, MpcSolution
from controller.reward import reward_eq7


@dataclass(frozen=True)
class RewardWeights:
    """Eq. 7 prices: discomfort w_c ($/°C/h), energy w_e ($/kWh), peak w_d ($/kW)."""

    w_c: float = 0.2
    w_e: float = 0.15
    w_d: float = 0.8
    band_c: float = 0.0

    def __post_init__(self) -> None:
        for name in ("w_c", "w_e", "w_d", "band_c"):
            if not getattr(self, name) >= 0:
                raise LearningError(f"{name}: must be ≥ 0, got {getattr(self, name)}")


def initial_cost_guess(weights: RewardWeights, u_max_kw: Tensor, horizon_h: int = 24) -> CostParams:
    r"""A starting θ_cost whose quadratic cost matches Eq. 7 at typical operating points.

    .. math::

        O = 2 w_c \quad(\tfrac12 O e^2 = w_c|e| \text{ at } e = 1\,°C), \qquad
        R_j = \frac{2\,(w_e + w_d/L)}{P^{max}_j / 2}
        \quad(\tfrac12 R_j P^2 = (w_e + w_d/L) P \text{ at } P = P^{max}_j/2),

    with the peak price spread over the L hours of the horizon. Zero prices are floored
    at 1e-6 so that the weights stay positive.

    Parameters
    ----------
    weights:
        Eq. 7 prices.
    u_max_kw:
        (B, 2) maximum powers, kW.
    horizon_h:
        Planning horizon L in hours.
    """
    u_max = torch.as_tensor(u_max_kw, dtype=torch.float64)
    if u_max.ndim != 2 or u_max.shape[1] != 2 or not bool((u_max > 0).all()):
        raise LearningError(f"u_max_kw: need positive (B, 2) maxima, got {tuple(u_max.shape)}")
    price = max(weights.w_e + weights.w_d / horizon_h, 1e-6)
    R = 2.0 * price / (u_max / 2.0)
    o_weight = torch.full_like(R[:, 0], 2.0 * max(weights.w_c, 1e-6))
    return CostParams(O=o_weight, R1=R[:, 0], R2=R[:, 1])


def plan_and_reward(
    params: ThermalParams,
    cost: CostParams,
    problems: PlanningProblems,
    weights: RewardWeights,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> tuple[MpcSolution, Tensor]:
    """Plan every problem with its building's θ and score it by Eq. 7.

    Parameters
    ----------
    params, cost:
        θ_state and θ_cost, each field (B,).
    problems:
        P planning problems over the B buildings.
    weights:
        Eq. 7 prices.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.

    Returns
    -------
    tuple
        The plan (P, T) and the (P,) reward in $ (differentiable w.r.t. θ_cost, θ_state).

    Raises
    ------
    LearningError
        If the MPC rejects an input or fails to converge.
    """
    b = problems.building
    try:
        plan = plan_tracking(
            params.select(b),
            cost.select(b),
            problems.x0_c,
            problems.t_out_c,
            problems.q_sol_wm2,
            problems.x_target_c,
            problems.u_min_kw,
            problems.u_max_kw,
            away_steps_of(problems),
            dt_h=dt_h,
            cop=cop,
        )
    except (MpcConvergenceError, ValueError) as exc:
        raise LearningError(f"mpc: planning failed: {exc}") from exc
    return plan, problem_reward(plan, problems, weights, dt_h=dt_h)


def problem_reward(
    plan: MpcSolution, problems: PlanningProblems, weights: RewardWeights, *, dt_h: float = 1.0
) -> Tensor:
    """(P,) Eq. 7 reward ($) of plans of ``problems`` against their ``x_target_c`` under
    ``weights``; one-sided (``below_only``) on the problems' away steps, if any.

    Parameters
    ----------
    plan:
        The (P, T) plans.
    problems:
        The P planning problems.
    weights:
        Eq. 7 prices.
    dt_h:
        Step length, hours.
    """
    return reward_eq7(
        plan.x,
        plan.u,
        problems.x_target_c,
        w_c=weights.w_c,
        w_e=weights.w_e,
        w_d=weights.w_d,
        dt_h=dt_h,
        band_c=weights.band_c,
        below_only=away_steps_of(problems),
    )


P = TypeVar("P", bound=PlanningProblems)


def repeat_problems(problems: P, copies: int, buildings: int) -> P:
    """``copies`` copies of a problem batch (its type and every tensor field kept, e.g. a
    home problem's away steps), copy j's problems pointing at buildings j·B + b."""
    out = {}
    for f in dataclasses.fields(problems):
        value = getattr(problems, f.name)
        if f.name == "building":
            value = torch.cat([value + j * buildings for j in range(copies)])
        elif isinstance(value, Tensor):
            value = torch.cat([value] * copies)
        out[f.name] = value
    return type(problems)(**out)


def reward_gradient(
    params: ThermalParams,
    raw: Tensor,
    problems: PlanningProblems,
    weights: RewardWeights,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> tuple[Tensor, Tensor]:
    """The mean Eq. 7 reward over each building's problems and its gradient with respect to
    r = log θ_cost (θ_state is held fixed).

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    raw:
        (B, 3) r = log θ_cost.
    problems:
        P planning problems over the B buildings.
    weights:
        Eq. 7 prices.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.

    Returns
    -------
    tuple of Tensor
        (B,) reward in $ and its (B, 3) gradient.
    """
    leaf = raw.detach().clone().requires_grad_(True)
    _, reward = plan_and_reward(
        params.detach(), CostParams.from_raw(leaf), problems, weights, dt_h=dt_h, cop=cop
    )
    mean = per_building_mean(reward, problems.building, raw.shape[0])
    (grad,) = torch.autograd.grad(mean.sum(), leaf)
    return mean.detach(), grad
