"""Cost calibration against Eq. 7: initial (offline) and online, with a perfect model."""

from __future__ import annotations

import json

import pytest
import torch
from numpy.testing import assert_allclose

from controller.learning import (
    AdamSettings,
    CalibrationState,
    InitialCalibrationConfig,
    LearningError,
    PlanningProblems,
    RewardWeights,
    initial_calibration,
    initial_cost_guess,
    online_calibration_step,
    plan_and_reward,
)
from controller.learning.synthetic import Weather, random_weather, reactive_thermostat
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import simulate_hours
from controller.reward import reward_eq7

T = 24
DAYS = 4
TRUE = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.95, alpha=3.0)
U_MAX = torch.tensor([[3.0, 3.0]], dtype=torch.float64)
DT = torch.float64


def _targets(hours: int) -> torch.Tensor:
    h = torch.arange(hours)
    return torch.where((h % 24 >= 6) & (h % 24 < 22), 21.0, 18.0).to(DT)


def _problems(building: int = 0, seed: int = 3) -> PlanningProblems:
    """Four representative days, each starting at midnight from a different temperature."""
    weather = random_weather(1, T * DAYS, seed=seed, mean_c=2.0)
    target = _targets(T * DAYS + 1)
    starts = range(0, T * DAYS, T)
    return PlanningProblems(
        building=torch.full((DAYS,), building, dtype=torch.int64),
        x0_c=torch.tensor([18.0, 19.5, 21.0, 20.0], dtype=DT),
        t_out_c=torch.stack([weather.t_out_c[0, s : s + T] for s in starts]),
        q_sol_wm2=torch.stack([weather.q_sol_wm2[0, s : s + T] for s in starts]),
        x_target_c=torch.stack([target[s + 1 : s + T + 1] for s in starts]),
        u_min_kw=torch.zeros(DAYS, 2, dtype=DT),
        u_max_kw=U_MAX.expand(DAYS, 2).clone(),
    )


PROBLEMS = _problems()


def test_initial_calibration_converges_and_improves_the_reward() -> None:
    weights = RewardWeights(w_c=0.2)
    result = initial_calibration(TRUE, PROBLEMS, weights)
    assert bool(result.converged[0])
    assert int(result.iterations[0]) < InitialCalibrationConfig().max_iter
    assert (result.cost.stack() > 0).all()
    assert float(result.reward_best[0]) > float(result.reward_initial[0])
    _, reward = plan_and_reward(TRUE, result.cost, PROBLEMS, weights)
    assert_allclose(float(reward.mean()), float(result.reward_best[0]), rtol=1e-9)
    # The winning start is the guess with O scaled by one of the multipliers.
    start = initial_cost_guess(weights, U_MAX).stack()[0]
    first = result.cost_history[0, 0]
    ratios = (first / start).tolist()
    assert_allclose(ratios[1:], [1.0, 1.0], rtol=1e-12)
    assert min(abs(ratios[0] / m - 1) for m in InitialCalibrationConfig().o_multipliers) < 1e-12
    # The common scale of θ_cost does not change the plan and is held fixed.
    assert_allclose(result.cost.stack().log().sum(), first.log().sum(), rtol=1e-9)


def _plan_metrics(w_c: float) -> tuple[float, float]:
    weights = RewardWeights(w_c=w_c)
    result = initial_calibration(TRUE, PROBLEMS, weights)
    plan, _ = plan_and_reward(TRUE, result.cost, PROBLEMS, weights)
    discomfort = float((plan.x - PROBLEMS.x_target_c).abs().sum(1).mean())  # °C·h per day
    energy = float(plan.u.sum((1, 2)).mean())  # kWh per day
    return discomfort, energy


def test_larger_discomfort_price_buys_comfort_with_energy() -> None:
    metrics = [_plan_metrics(w_c) for w_c in (0.02, 0.2, 2.0)]
    discomfort = [m[0] for m in metrics]
    energy = [m[1] for m in metrics]
    assert discomfort[0] > discomfort[1] > discomfort[2]
    assert energy[0] < energy[1] < energy[2]


def test_calibrated_mpc_beats_a_reactive_thermostat_over_a_day() -> None:
    weights = RewardWeights(w_c=0.2)
    cost = initial_calibration(TRUE, PROBLEMS, weights).cost
    plan, _ = plan_and_reward(TRUE, cost, PROBLEMS, weights)
    params = ThermalParams.from_tensor(TRUE.stack().expand(DAYS, -1).clone())
    # Apply the planned powers to the (perfectly modelled) house.
    x_mpc = simulate_hours(params, PROBLEMS.x0_c, plan.u, PROBLEMS.t_out_c, PROBLEMS.q_sol_wm2)
    r_mpc = reward_eq7(x_mpc, plan.u, PROBLEMS.x_target_c, w_c=0.2)
    x_th, u_th = reactive_thermostat(
        params,
        Weather(PROBLEMS.t_out_c, PROBLEMS.q_sol_wm2),
        PROBLEMS.x_target_c,
        x0_c=PROBLEMS.x0_c,
    )
    r_th = reward_eq7(x_th[:, 1:], u_th, PROBLEMS.x_target_c, w_c=0.2)
    assert float(r_mpc.mean()) > float(r_th.mean()) + 0.1 * abs(float(r_th.mean()))
    assert (r_mpc > r_th).all()


def test_online_calibration_raises_the_reward_and_keeps_costs_positive() -> None:
    weights = RewardWeights(w_c=0.2)
    # A deliberately poor start: heating far too cheap relative to comfort.
    state = CalibrationState.start(CostParams.create(O=0.4, R1=0.01, R2=0.01))
    rewards = []
    for _ in range(30):
        step = online_calibration_step(state, TRUE, PROBLEMS, weights)
        rewards.append(float(step.reward_before[0]))
        # The service stores the state as JSON between hours.
        state = CalibrationState.from_json(json.loads(json.dumps(step.state.to_json())))
        assert (state.cost.stack() > 0).all()
    _, final = plan_and_reward(TRUE, state.cost, PROBLEMS, weights)
    assert float(final.mean()) > rewards[0] + 0.05 * abs(rewards[0])
    assert int(state.step[0]) == 30


def test_json_round_trip_continues_exactly() -> None:
    weights = RewardWeights(w_c=0.5)
    state = CalibrationState.start(initial_cost_guess(weights, U_MAX))
    a = online_calibration_step(state, TRUE, PROBLEMS, weights, steps=2).state
    b = online_calibration_step(state, TRUE, PROBLEMS, weights).state
    b = CalibrationState.from_json(json.loads(json.dumps(b.to_json())))
    b = online_calibration_step(b, TRUE, PROBLEMS, weights).state
    assert_allclose(a.raw.numpy(), b.raw.numpy(), rtol=1e-12)
    assert_allclose(a.v.numpy(), b.v.numpy(), rtol=1e-12)


def test_buildings_calibrate_independently_in_one_batch() -> None:
    other = ThermalParams.create(C=4.0, R_m=3.0, R_out=8.0, T_m=18.0, eta=0.9, alpha=1.5)
    both_params = ThermalParams.from_tensor(torch.cat([TRUE.stack(), other.stack()]))
    p1 = _problems(building=1, seed=5)
    both = PlanningProblems.concat([PROBLEMS, p1])
    weights = RewardWeights(w_c=0.2)
    cfg = InitialCalibrationConfig(max_iter=15)
    joint = initial_calibration(both_params, both, weights, config=cfg)
    alone = initial_calibration(TRUE, PROBLEMS, weights, config=cfg)
    assert_allclose(joint.cost.stack()[0].numpy(), alone.cost.stack()[0].numpy(), rtol=1e-8)


def test_bad_inputs_are_errors() -> None:
    weights = RewardWeights()
    two = ThermalParams.from_tensor(TRUE.stack().expand(2, -1).clone())
    with pytest.raises(LearningError, match=r"^problems: building 1"):
        initial_calibration(two, PROBLEMS, weights)
    with pytest.raises(LearningError, match=r"^calibration_state"):
        CalibrationState.from_json([{"raw": {"O": 1.0}, "m": [], "v": [], "step": 0}])
    with pytest.raises(LearningError, match=r"^w_c"):
        RewardWeights(w_c=-1.0)
    with pytest.raises(LearningError, match=r"^lr"):
        AdamSettings(lr=0.0)
