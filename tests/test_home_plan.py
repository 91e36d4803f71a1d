"""The home's rules in the plan (controller.agent.problem through agent.plan): power cap,
minimum modulation, lockouts, the tariff term and κ, the comfort band; the readings check
and the plan's reason."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from controller.agent import hourly as agent
from controller.agent.problem import (
    KAPPA_GRID,
    choose_kappa,
    enforce_equipment,
    plan_reward,
    price_linear_cost,
)
from controller.learning import CalibrationState, RewardWeights, initial_cost_guess
from controller.model.params import ThermalParams
from controller.model.thermal import simulate_hours
from service.cycle.planning.explain import explain_plan
from service.cycle.storage.readings import reading_problem

T = 24
F64 = torch.float64
U_MAX = torch.tensor([[3.0, 6.0]], dtype=F64)
PARAMS = ThermalParams.from_dicts([dict(C=3.0, R_m=1.5, R_out=4.0, T_m=20.0, eta=0.99, alpha=3.0)])
MODEL = agent.AgentModel(PARAMS, CalibrationState.start(initial_cost_guess(RewardWeights(), U_MAX)))
T_OUT = (-6.0 + 4.0 * torch.sin(torch.arange(T, dtype=F64) / T * 2 * np.pi))[None]
Q_SOL = torch.zeros(1, T, dtype=F64)
TARGET = torch.tensor([[18.0] * 5 + [21.0] * 16 + [18.0] * 3], dtype=F64)
X0 = torch.tensor([18.5], dtype=F64)
NIGHT_DAY = torch.tensor([[0.05] * 7 + [0.40] * 15 + [0.05] * 2], dtype=F64)


def one(value: float) -> torch.Tensor:
    return torch.tensor([value], dtype=F64)


def solve(**options: torch.Tensor) -> agent.HourPlan:
    return agent.plan(MODEL, agent.hour_problem(X0, T_OUT, Q_SOL, TARGET, U_MAX, **options))


def test_power_cap_holds_in_every_planned_hour_and_x_follows_the_model() -> None:
    free = solve()
    assert float(free.u_kw.sum(-1).max()) > 3.0  # the cap below binds
    capped = solve(power_cap_kw=one(2.5))
    total = capped.u_kw.sum(-1)
    assert float(total.max()) <= 2.5 + 1e-9
    ref = simulate_hours(PARAMS, X0, capped.u_kw, T_OUT, Q_SOL)
    assert_allclose(capped.x_c.numpy(), ref.numpy(), atol=1e-6)


def test_minimum_modulation_leaves_no_tiny_heat_pump_commands() -> None:
    free = solve()
    small = (free.u_kw[..., 0] > 1e-3) & (free.u_kw[..., 0] < 1.2)
    assert bool(small.any())  # without the rule some commands are below 1.2 kW
    plan = solve(hp_min_kw=one(1.2))
    hp = plan.u_kw[0, :, 0].numpy()
    assert ((hp <= 1e-4) | (hp >= 1.2 - 1e-6)).all()
    ref = simulate_hours(PARAMS, X0, plan.u_kw, T_OUT, Q_SOL)
    assert_allclose(plan.x_c.numpy(), ref.numpy(), atol=1e-6)


def test_lockouts_from_the_forecast() -> None:
    plan = solve(hp_lockout_below_c=one(-8.0), bh_lockout_above_c=one(-5.0))
    t_out = T_OUT[0].numpy()
    u = plan.u_kw[0].numpy()
    assert (t_out < -8.0).any() and (t_out > -5.0).any()
    assert (u[t_out < -8.0, 0] == 0).all() and (u[t_out > -5.0, 1] == 0).all()
    assert u[t_out > -5.0, 0].sum() > 0  # the heat pump carries those hours


def test_a_day_night_tariff_moves_energy_into_cheap_hours() -> None:
    flat = solve(price_usd_per_kwh=torch.full((1, T), float(NIGHT_DAY.mean()), dtype=F64))
    tou = solve(price_usd_per_kwh=NIGHT_DAY)
    assert flat.kappa is None and tou.kappa is not None and float(tou.kappa[0]) > 0
    cheap = (NIGHT_DAY[0] < 0.1).numpy()
    e_flat, e_tou = flat.u_kw[0].sum(-1).numpy(), tou.u_kw[0].sum(-1).numpy()
    assert e_tou[cheap].sum() / e_tou.sum() > e_flat[cheap].sum() / e_flat.sum() + 0.05
    # The chosen κ is the grid's best by Eq. 7 under the hourly prices, so never worse
    # than ignoring the tariff (κ = 0).
    problem = agent.hour_problem(X0, T_OUT, Q_SOL, TARGET, U_MAX, price_usd_per_kwh=NIGHT_DAY)
    rewards = []
    assert problem.w_d is not None
    for k in KAPPA_GRID:
        kappa, _ = choose_kappa(PARAMS, MODEL.cost, problem, grid=(k,))
        base = price_linear_cost(NIGHT_DAY, MODEL.cost, U_MAX, problem.w_d)
        x, u, _ = enforce_equipment(PARAMS, MODEL.cost, problem, base * k)
        rewards.append(float(plan_reward(problem, x, u)[0]))
        assert float(kappa[0]) == k
    best = float(plan_reward(problem, tou.x_c, tou.u_kw)[0])
    assert best == pytest.approx(max(rewards), abs=1e-9) and best >= rewards[0]


def test_the_comfort_band_is_a_shifted_target_not_a_constraint() -> None:
    plain, banded = solve(), solve(band_c=one(1.0))
    day = (TARGET[0] == 21.0).numpy()
    assert float(banded.x_c[0, day].mean()) < float(plain.x_c[0, day].mean()) - 0.3
    assert float(banded.u_kw.sum()) < float(plain.u_kw.sum())
    problem = agent.hour_problem(X0, T_OUT, Q_SOL, TARGET, U_MAX, band_c=one(1.0))
    assert_allclose(problem.x_target_c.numpy(), (TARGET - 0.8).numpy())
    # An unreachable band (cold start, heat pump locked out, no backup) still plans.
    cold = agent.hour_problem(
        torch.tensor([10.0], dtype=F64), T_OUT, Q_SOL, TARGET,
        torch.tensor([[3.0, 0.0]], dtype=F64), band_c=one(0.5), hp_lockout_below_c=one(5.0),
    )  # fmt: skip
    out = agent.plan(MODEL, cold)
    assert float(out.u_kw.abs().max()) == 0.0 and bool(torch.isfinite(out.x_c).all())


def test_stacked_problems_plan_as_each_alone() -> None:
    a = agent.hour_problem(X0, T_OUT, Q_SOL, TARGET, U_MAX, power_cap_kw=one(2.5))
    b = agent.hour_problem(X0 + 1, T_OUT, Q_SOL, TARGET, U_MAX, price_usd_per_kwh=NIGHT_DAY)
    both = agent.stack_problems([a, b])
    two = agent.AgentModel(
        ThermalParams.from_tensor(PARAMS.stack().repeat(2, 1)),
        CalibrationState.start(initial_cost_guess(RewardWeights(), U_MAX.repeat(2, 1))),
    )
    joint = agent.plan(two, both)
    for i, p in enumerate((a, b)):
        alone = agent.plan(MODEL, p)
        assert_allclose(joint.u_kw[i].numpy(), alone.u_kw[0].numpy(), atol=1e-6)


def _samples(values: list[float], step_s: int = 300, p_hp: float = 1.0) -> list[tuple]:
    return [(k * step_s, v, 0.1 * k, 0.0, p_hp * (k % 2), 0.0, False) for k, v in enumerate(values)]


def test_readings_stuck_or_jumping_are_flagged_and_normal_ones_are_not() -> None:
    rng = np.random.default_rng(0)
    normal = list(20.0 + np.cumsum(rng.normal(0, 0.05, 72)))
    assert reading_problem(_samples(normal)) is None
    stuck = reading_problem(_samples([20.5] * 72))
    assert stuck is not None and "stuck" in stuck
    jump = reading_problem(_samples([*normal[:-1], normal[-2] + 6.0]))
    assert jump is not None and "jumped" in jump
    # A jump long ago no longer matters; a constant reading for less than 6 h is fine.
    assert reading_problem(_samples([*normal[:10], normal[9] + 6.0, *normal[11:]])) is None
    assert reading_problem(_samples([20.5] * 60)) is None


def test_reason_tells_hold_away_price_and_lockouts() -> None:
    x = np.full(T, 20.0)
    u = np.zeros((T, 2))
    u[0] = [1.5, 0.0]
    target = np.full(T, 21.0)
    hold = explain_plan(
        hour_ts=0, x_c=x, u_kw=u, target_c=target, x0_c=20.0, p_hp_max_kw=3.0, timezone="UTC",
        target_source=("hold",) * 5 + ("schedule",) * 19,
    )  # fmt: skip
    assert hold.startswith("Hold at 21 °C active until 06:00;")
    away_target = np.array([15.0] * 6 + [21.0] * 18)
    xa = np.array([16.0] * 5 + [21.0] * 19)
    away = explain_plan(
        hour_ts=0, x_c=xa, u_kw=u, target_c=away_target, x0_c=15.5, p_hp_max_kw=3.0,
        timezone="UTC", target_source=("away",) * 6 + ("schedule",) * 18,
        price_usd_per_kwh=NIGHT_DAY[0].numpy(), bh_locked=np.ones(T, dtype=bool), band_c=0.5,
    )  # fmt: skip
    assert (
        away.startswith("Away until 07:00 at 15 °C")
        and "pre-heating for the return at 07:00" in away
    )
    assert "cheap price" in away and "backup locked out" in away and "comfort band" in away
