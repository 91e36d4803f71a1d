"""The hourly-shaped quadratic cost: its plan, gradient, projection and calibration."""

from __future__ import annotations

import torch
from numpy.testing import assert_allclose

from controller.learning import AdamSettings, PlanningProblems, RewardWeights
from controller.learning.shaping import (
    N_SCALE,
    ShapedCalibrationConfig,
    ShapedCalibrationState,
    ShapedCost,
    hours_of_steps,
    plan_shaped,
    shaped_ascent,
    shaped_initial_calibration,
    shaped_reward_gradient,
)
from controller.learning.synthetic import random_weather
from controller.model.params import CostParams, ThermalParams
from controller.mpc import mpc_plan

T = 24
TRUE = ThermalParams.create(C=3.0, R_m=1.5, R_out=4.0, T_m=20.0, eta=0.99, alpha=3.0)
COST = CostParams.create(O=0.5, R1=0.05, R2=0.5)
DT = torch.float64


def _problems(days: int = 3) -> PlanningProblems:
    weather = random_weather(1, T * days, seed=5, mean_c=2.0)
    h = torch.arange(T * days + 1)
    target = torch.where((h % 24 >= 6) & (h % 24 < 22), 21.0, 18.0).to(DT)
    starts = range(0, T * days, T)
    return PlanningProblems(
        building=torch.zeros(days, dtype=torch.int64),
        x0_c=torch.full((days,), 18.0, dtype=DT),
        t_out_c=torch.stack([weather.t_out_c[0, s : s + T] for s in starts]),
        q_sol_wm2=torch.stack([weather.q_sol_wm2[0, s : s + T] for s in starts]),
        x_target_c=torch.stack([target[s + 1 : s + T + 1] for s in starts]),
        u_min_kw=torch.zeros(days, 2, dtype=DT),
        u_max_kw=torch.tensor([[3.0, 6.0]], dtype=DT).expand(days, 2).clone(),
    )


PROBLEMS = _problems()
HOURS = hours_of_steps(torch.zeros(PROBLEMS.count, dtype=torch.int64), T)


def test_hours_of_steps_are_the_hours_each_step_ends_in() -> None:
    hours = hours_of_steps(torch.tensor([0, 23]), 3)
    assert hours.tolist() == [[1, 2, 3], [0, 1, 2]]


def test_shape_enters_the_mpc_as_target_offsets_and_linear_weights() -> None:
    offsets = torch.zeros(1, 24, dtype=DT)
    offsets[0, 6:9] = torch.tensor([-1.5, -1.0, -0.5], dtype=DT)
    linear = torch.tensor([[0.01, 0.3]], dtype=DT)
    shaped = ShapedCost.start(COST, linear, offsets)
    plan = plan_shaped(TRUE, shaped.raw, PROBLEMS, HOURS)
    # The same plan from mpc_plan with the shifted target and u_lin written out by hand.
    target = PROBLEMS.x_target_c + offsets[0, HOURS]
    reference = mpc_plan(
        TRUE.select([0, 0, 0]),
        CostParams(*(v.expand(3) for v in COST.stack()[0])),
        PROBLEMS.x0_c,
        PROBLEMS.t_out_c,
        PROBLEMS.q_sol_wm2,
        target,
        PROBLEMS.u_min_kw,
        PROBLEMS.u_max_kw,
        u_lin=linear[:, None, :].expand(3, T, 2),
    )
    assert_allclose(plan.u.numpy(), reference.u.numpy(), atol=1e-9)
    assert_allclose(shaped.linear.numpy(), linear.numpy())
    assert_allclose(shaped.offsets_c.numpy(), offsets.numpy())


def test_plan_is_invariant_to_a_common_scale_of_the_weights() -> None:
    shaped = ShapedCost.start(COST, torch.tensor([[0.01, 0.3]], dtype=DT))
    scaled = shaped.raw.clone()
    scaled[:, :N_SCALE] += 1.7  # every weight times e^1.7
    a = plan_shaped(TRUE, shaped.raw, PROBLEMS, HOURS)
    b = plan_shaped(TRUE, scaled, PROBLEMS, HOURS)
    assert_allclose(a.u.numpy(), b.u.numpy(), atol=1e-7)


def test_reward_gradient_matches_finite_differences() -> None:
    shaped = ShapedCost.start(COST, torch.tensor([[0.01, 0.3]], dtype=DT))
    weights = RewardWeights()
    _, grad = shaped_reward_gradient(TRUE, shaped.raw, PROBLEMS, HOURS, weights)
    for j in (0, 2, 4, N_SCALE + 7, N_SCALE + 12):
        step = torch.zeros_like(shaped.raw)
        step[0, j] = 1e-6
        up, _ = shaped_reward_gradient(TRUE, shaped.raw + step, PROBLEMS, HOURS, weights)
        down, _ = shaped_reward_gradient(TRUE, shaped.raw - step, PROBLEMS, HOURS, weights)
        numeric = float((up - down)[0]) / 2e-6
        assert_allclose(float(grad[0, j]), numeric, rtol=1e-3, atol=1e-6)


def test_ascent_keeps_the_mean_log_weight_and_clamps_the_offsets() -> None:
    state = ShapedCalibrationState.start(ShapedCost.start(COST, torch.tensor([[0.1, 0.1]])))
    grad = torch.randn(1, N_SCALE + 24, generator=torch.Generator().manual_seed(1), dtype=DT)
    new = shaped_ascent(state, grad, AdamSettings(lr=10.0), offset_limit_c=2.0)
    before = state.shaped.raw[:, :N_SCALE].mean()
    assert_allclose(float(new.shaped.raw[:, :N_SCALE].mean()), float(before), atol=1e-12)
    assert float(new.shaped.offsets_c.abs().max()) <= 2.0


def test_initial_calibration_improves_the_reward() -> None:
    config = ShapedCalibrationConfig(max_iter=30, o_multipliers=(1.0,), linear_fractions=(0.1,))
    result = shaped_initial_calibration(TRUE, PROBLEMS, HOURS, RewardWeights(), COST, config)
    assert float(result.reward_best[0]) > float(result.reward_initial[0])
    best = plan_shaped(TRUE, result.shaped.raw, PROBLEMS, HOURS)
    assert torch.isfinite(best.u).all()
    row = result.shaped.to_json()[0]
    assert set(row) == {"O", "R1", "R2", "S1", "S2", "offsets_c"}
