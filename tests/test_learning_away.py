"""θ_cost calibration (paper and shaped form) plans and scores away steps one-sidedly,
as the home's hourly plan does: against an independent solver of the one-sided problem,
a hand-written Eq. 7, and the agent's own plan."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from numpy.typing import NDArray
from scipy.optimize import minimize

from controller.agent import hourly as agent
from controller.agent.config import AgentModel
from controller.learning import (
    CalibrationState,
    InitialCalibrationConfig,
    PlanningProblems,
    RewardWeights,
    initial_calibration,
    initial_cost_guess,
    online_calibration_step,
    plan_and_reward,
)
from controller.learning.planning import repeat_problems, reward_gradient
from controller.learning.shaping import (
    ShapedCost,
    hours_of_steps,
    plan_shaped,
    shaped_reward_gradient,
)
from controller.learning.synthetic import random_weather
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import simulate_hours
from controller.solver.one_sided import one_sided_objective

F64 = torch.float64
T = 24
TRUE = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.95, alpha=3.0)
U_MAX = torch.tensor([[3.0, 3.0]], dtype=F64)
WEIGHTS = RewardWeights(w_c=0.6, w_e=0.15, w_d=0.8)


def _home_problem(seed: int = 5, away_hours: int = 12) -> agent.HourProblem:
    """A home problem from the agent's builder: warm at 21 °C, away at 15 °C for the first
    ``away_hours`` steps, then back to 21 °C."""
    weather = random_weather(1, T, seed=seed, mean_c=0.0)
    away = torch.arange(T) < away_hours
    target = torch.where(away, 15.0, 21.0).to(F64)[None]
    return agent.hour_problem(
        torch.tensor([21.0], dtype=F64),
        weather.t_out_c,
        weather.q_sol_wm2,
        target,
        U_MAX,
        price_usd_per_kwh=torch.full((1, T), WEIGHTS.w_e, dtype=F64),
        w_c=torch.tensor([WEIGHTS.w_c], dtype=F64),
        w_d=torch.tensor([WEIGHTS.w_d], dtype=F64),
        away_steps=away[None],
    )


def _reference_plan(
    problem: PlanningProblems,
    cost: CostParams,
    target_c: torch.Tensor,
    away: torch.Tensor,
    s: torch.Tensor | None = None,
) -> NDArray[np.float64]:
    """x (T,) of the u minimising J (one-sided squared tracking + quadratic and linear
    power cost) by L-BFGS-B over the model's roll-out, independent of the box QP."""
    hi = problem.u_max_kw[0]
    hi = hi[None].expand(T, 2) if hi.ndim == 1 else hi

    def fun(flat: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        u = torch.tensor(flat.reshape(1, T, 2), dtype=F64, requires_grad=True)
        x = simulate_hours(TRUE, problem.x0_c[:1], u, problem.t_out_c[:1], problem.q_sol_wm2[:1])
        r = torch.stack([cost.R1, cost.R2], dim=1)
        value = one_sided_objective(x, u, target_c[None], away[None], cost.O, r, s).sum()
        (grad,) = torch.autograd.grad(value, u)
        return float(value.detach()), grad.numpy().ravel()

    bounds = [(0.0, float(h)) for h in hi.numpy().ravel()]
    opts = {"ftol": 1e-16, "gtol": 1e-11, "maxiter": 20000, "maxfun": 40000}
    res = minimize(fun, np.zeros(2 * T), jac=True, bounds=bounds, method="L-BFGS-B", options=opts)
    u = torch.tensor(res.x.reshape(1, T, 2), dtype=F64)
    x = simulate_hours(TRUE, problem.x0_c[:1], u, problem.t_out_c[:1], problem.q_sol_wm2[:1])
    return x[0].numpy()


def _eq7_by_hand(
    x: NDArray[np.float64], u: NDArray[np.float64], target: NDArray[np.float64], away: NDArray
) -> float:
    power = u.sum(-1)
    miss = np.where(away, np.maximum(target - x, 0.0), np.abs(x - target))
    return float(-WEIGHTS.w_d * power.max() - (WEIGHTS.w_e * power + WEIGHTS.w_c * miss).sum())


def test_the_calibration_plan_is_one_sided_and_the_homes_plan() -> None:
    problem = _home_problem()
    cost = initial_cost_guess(WEIGHTS, U_MAX)
    plan, reward = plan_and_reward(TRUE, cost, problem, WEIGHTS)
    away = problem.away_steps
    assert away is not None
    x_ref = _reference_plan(problem, cost, problem.x_target_c[0], away[0])
    assert_allclose(plan.x[0].numpy(), x_ref, atol=2e-4)
    target = problem.x_target_c[0].numpy()
    hand = _eq7_by_hand(plan.x[0].numpy(), plan.u[0].numpy(), target, away[0].numpy())
    assert_allclose(float(reward[0]), hand, rtol=1e-12)
    # The house is warmer than the away target at times: two-sided scoring would differ.
    assert bool((plan.x[0][away[0]] > problem.x_target_c[0][away[0]] + 0.5).any())
    # The same plan as the home's hourly plan (agent.plan, flat price, no equipment).
    model = AgentModel(TRUE, CalibrationState.start(cost))
    home = agent.plan(model, problem)
    assert_allclose(plan.x.numpy(), home.x_c.numpy(), atol=1e-6)


def test_the_shaped_plan_is_one_sided_about_its_shifted_target() -> None:
    problem = _home_problem(seed=8, away_hours=9)
    cost = initial_cost_guess(WEIGHTS, U_MAX)
    rng = np.random.default_rng(2)
    offsets = torch.tensor(rng.uniform(-1.0, 1.0, (1, 24)), dtype=F64)
    shaped = ShapedCost.start(cost, torch.tensor([[0.02, 0.3]], dtype=F64), offsets)
    hours = hours_of_steps(torch.tensor([7]), T)
    plan = plan_shaped(TRUE, shaped.raw, problem, hours)
    away = problem.away_steps
    assert away is not None
    shifted = problem.x_target_c[0] + torch.gather(offsets, 1, hours)[0]
    s = shaped.linear[:, None, :].expand(1, T, 2)
    x_ref = _reference_plan(problem, cost, shifted, away[0], s)
    assert_allclose(plan.x[0].numpy(), x_ref, atol=2e-4)
    # Scored one-sidedly against the unshifted target.
    reward, grad = shaped_reward_gradient(TRUE, shaped.raw, problem, hours, WEIGHTS)
    target = problem.x_target_c[0].numpy()
    hand = _eq7_by_hand(plan.x[0].numpy(), plan.u[0].numpy(), target, away[0].numpy())
    assert_allclose(float(reward[0]), hand, rtol=1e-9)
    assert bool(torch.isfinite(grad).all()) and float(grad.abs().sum()) > 0


def test_online_step_scores_the_one_sided_plan_and_its_gradient_points_uphill() -> None:
    problem = _home_problem(seed=11)
    cost = initial_cost_guess(WEIGHTS, U_MAX)
    state = CalibrationState.start(cost)
    step = online_calibration_step(state, TRUE, problem, WEIGHTS)
    _, reward = plan_and_reward(TRUE, cost, problem, WEIGHTS)
    assert_allclose(step.reward_before.numpy(), reward.numpy(), rtol=1e-12)
    # Along the (approximate, fixed-MM-target) gradient the true one-sided reward rises.
    mean, grad = reward_gradient(TRUE, state.raw, problem, WEIGHTS)
    direction = grad - grad.mean(1, keepdim=True)  # the plan ignores a common scale
    assert float(direction.norm()) > 0
    step_raw = state.raw + 0.02 * direction / direction.norm()
    _, moved = plan_and_reward(TRUE, CostParams.from_raw(step_raw), problem, WEIGHTS)
    assert float(moved[0]) > float(mean[0])


def test_repeated_problems_keep_their_away_steps_and_point_at_the_right_building() -> None:
    problem = _home_problem()
    twice = repeat_problems(problem, 3, 1)
    assert type(twice) is type(problem)
    assert twice.building.tolist() == [0, 1, 2]
    assert twice.away_steps is not None and problem.away_steps is not None
    assert torch.equal(twice.away_steps, problem.away_steps.repeat(3, 1))
    assert torch.equal(twice.comfort_target_c, problem.comfort_target_c.repeat(3, 1))


@pytest.mark.parametrize("with_away", [True, False])
def test_initial_calibration_of_a_home_problem_scores_away_hours_one_sidedly(
    with_away: bool,
) -> None:
    """Its best reward is the one-sided Eq. 7 of its own plan (independent scoring)."""
    problem = _home_problem(seed=4)
    if not with_away:  # the same problem without the away flags: two-sided everywhere
        problem = dataclasses.replace(problem, away_steps=None)
    config = InitialCalibrationConfig(max_iter=6, o_multipliers=(1.0,))
    start = initial_cost_guess(WEIGHTS, U_MAX)
    result = initial_calibration(TRUE, problem, WEIGHTS, start, config)
    plan, _ = plan_and_reward(TRUE, result.cost, problem, WEIGHTS)
    away = (torch.arange(T) < 12).numpy() if with_away else np.zeros(T, dtype=bool)
    target = problem.x_target_c[0].numpy()
    hand = _eq7_by_hand(plan.x[0].numpy(), plan.u[0].numpy(), target, away)
    assert_allclose(float(result.reward_best[0]), hand, rtol=1e-9)
