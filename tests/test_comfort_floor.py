"""The comfort floor in the plan (controller.agent.comfort_floor through agent.plan): no plan
predicts below ``min_indoor_c`` when the equipment can hold it, backup heat is used past
the balance point when the heat pump alone cannot, and a house below the floor recovers
at full power."""

from __future__ import annotations

import numpy as np
import torch
from numpy.testing import assert_allclose

from controller.agent import hourly as agent
from controller.agent.comfort_floor import enforce_floor
from controller.learning import CalibrationState
from controller.model.params import CostParams, ParamBounds, ThermalParams
from controller.model.thermal import simulate_hours

T = 24
F64 = torch.float64
U_MAX = torch.tensor([[3.0, 6.0]], dtype=F64)
PARAMS = ThermalParams.from_dicts([dict(C=3.0, R_m=1.5, R_out=4.0, T_m=18.0, eta=0.99, alpha=3.0)])
T_OUT = (-6.0 + 4.0 * torch.sin(torch.arange(T, dtype=F64) / T * 2 * np.pi))[None]
Q_SOL = torch.zeros(1, T, dtype=F64)
TARGET = torch.full((1, T), 21.0, dtype=F64)
X0 = torch.tensor([17.0], dtype=F64)
# Discomfort nearly free against energy: the cheapest plan lets the house go cold.
STINGY = CostParams.create(O=1e-3, R1=1.0, R2=1.0)


def one(value: float) -> torch.Tensor:
    return torch.tensor([value], dtype=F64)


def plan(
    cost: CostParams = STINGY, x0: torch.Tensor = X0, **options: torch.Tensor
) -> agent.HourPlan:
    model = agent.AgentModel(PARAMS, CalibrationState.start(cost))
    return agent.plan(model, agent.hour_problem(x0, T_OUT, Q_SOL, TARGET, U_MAX, **options))


def test_without_a_floor_the_stingy_plan_goes_cold_and_with_it_never_below() -> None:
    free = plan()
    assert float(free.x_c.min()) < 14.0  # the floor below binds
    floored = plan(min_indoor_c=one(16.0))
    assert float(floored.x_c.min()) >= 16.0 - 1e-9
    # x is the model's roll-out of the planned powers, within the equipment's bounds.
    ref = simulate_hours(PARAMS, X0, floored.u_kw, T_OUT, Q_SOL)
    assert_allclose(floored.x_c.numpy(), ref.numpy(), atol=1e-9)
    assert float(floored.u_kw.min()) >= 0.0
    assert bool((floored.u_kw <= U_MAX[:, None, :] + 1e-9).all())


def test_the_floor_uses_the_heat_pump_before_the_backup() -> None:
    floored = plan(min_indoor_c=one(16.0))
    # The heat pump (COP > 1) can hold 16 °C here: no backup heat is planned for it.
    hp_full = simulate_hours(PARAMS, X0, torch.stack(
        [torch.full((1, T), 3.0, dtype=F64), torch.zeros(1, T, dtype=F64)], -1
    ), T_OUT, Q_SOL)  # fmt: skip
    assert float(hp_full.min()) > 16.0
    free = plan()
    assert_allclose(floored.u_kw[..., 1].numpy(), free.u_kw[..., 1].numpy(), atol=1e-9)
    assert float(floored.u_kw[..., 0].sum()) > float(free.u_kw[..., 0].sum()) + 1.0


def test_backup_past_the_balance_point_when_the_heat_pump_cannot_hold_the_floor() -> None:
    # The heat pump is capped at 0.5 kW; backup locked out above −30 °C (always, here).
    options = dict(min_indoor_c=one(16.0), bh_lockout_above_c=one(-30.0))
    small = torch.tensor([[0.5, 6.0]], dtype=F64)
    model = agent.AgentModel(PARAMS, CalibrationState.start(STINGY))
    locked = agent.plan(model, agent.hour_problem(X0, T_OUT, Q_SOL, TARGET, small,
                                                  bh_lockout_above_c=one(-30.0)))  # fmt: skip
    assert float(locked.u_kw[..., 1].max()) < 1e-9 and float(locked.x_c.min()) < 16.0
    floored = agent.plan(model, agent.hour_problem(X0, T_OUT, Q_SOL, TARGET, small, **options))
    assert float(floored.x_c.min()) >= 16.0 - 1e-9
    assert float(floored.u_kw[..., 1].max()) > 0.1


def test_an_away_target_below_the_floor_is_raised_to_it() -> None:
    away = torch.ones(1, T, dtype=torch.bool)
    model = agent.AgentModel(PARAMS, CalibrationState.start(CostParams.create(O=1, R1=1, R2=1)))
    low = torch.full((1, T), 10.0, dtype=F64)
    result = agent.plan(model, agent.hour_problem(
        X0, T_OUT, Q_SOL, low, U_MAX, away_steps=away, min_indoor_c=one(16.0)
    ))  # fmt: skip
    assert float(result.x_c.min()) >= 16.0 - 1e-9


def test_a_house_far_below_the_floor_recovers_at_full_power() -> None:
    cold = plan(x0=one(8.0), min_indoor_c=one(16.0))
    assert float(cold.u_kw[0, 0].sum()) == 9.0  # heat pump and backup at their limits
    assert float(cold.x_c[0, 0]) > 8.0
    assert float(cold.x_c.min()) >= float(cold.x_c[0, 0]) - 1e-9
    assert float(cold.x_c[0, -1]) >= 16.0 - 1e-9  # back above the floor within the day


def test_cap_and_minimum_modulation_hold_in_the_repair() -> None:
    floored = plan(min_indoor_c=one(16.0), power_cap_kw=one(4.0), hp_min_kw=one(1.0))
    hp = floored.u_kw[..., 0]
    assert float(floored.x_c.min()) >= 16.0 - 1e-9
    assert float(floored.u_kw.sum(-1).max()) <= 4.0 + 1e-9
    assert not bool(((hp > 1e-6) & (hp < 1.0 - 1e-9)).any())


def test_random_houses_never_plan_below_a_feasible_floor() -> None:
    """Property over random houses inside the physical bounds, forecasts, costs and floors:
    whenever full power keeps the house above the floor, the plan does too."""
    gen = torch.Generator().manual_seed(7)
    B = 64
    low, high = ParamBounds().low_high(F64)
    theta = low + (high - low) * torch.rand(B, 6, generator=gen, dtype=F64)
    theta[:, 3] = 5.0 + 15.0 * torch.rand(B, generator=gen, dtype=F64)  # T_m 5–20 °C
    params = ThermalParams.from_tensor(theta)
    t_out = (
        -20.0
        + 25.0 * torch.rand(B, 1, generator=gen, dtype=F64)
        + torch.randn(B, T, generator=gen, dtype=F64)
    )
    q_sol = torch.zeros(B, T, dtype=F64)
    floor = 14.0 + 4.0 * torch.rand(B, generator=gen, dtype=F64)
    x0 = floor + 3.0 * torch.rand(B, generator=gen, dtype=F64)
    u_max = torch.tensor([[3.0, 6.0]], dtype=F64).expand(B, 2) * (
        0.3 + torch.rand(B, 1, generator=gen, dtype=F64)
    )
    cost = CostParams(*(10 ** (-3 + 3 * torch.rand(3, B, generator=gen, dtype=F64))))
    target = torch.full((B, T), 20.0, dtype=F64)
    model = agent.AgentModel(params, CalibrationState.start(cost))
    result = agent.plan(model, agent.hour_problem(
        x0, t_out, q_sol, target, u_max, min_indoor_c=floor
    ))  # fmt: skip
    full = simulate_hours(params, x0, u_max[:, None, :].expand(B, T, 2), t_out, q_sol)
    feasible = (full >= floor[:, None]).all(1)
    assert int(feasible.sum()) >= B // 2
    worst = (result.x_c - floor[:, None]).amin(1)
    assert float(worst[feasible].min()) >= -1e-9
    # Where it cannot be held, each hour is at the floor or as warm as full power gets it.
    assert bool((result.x_c >= torch.minimum(full, floor[:, None]) - 1e-6).all())


def test_enforce_floor_returns_a_plan_above_the_floor_unchanged() -> None:
    u = torch.full((1, T, 2), 1.0, dtype=F64)
    x = simulate_hours(PARAMS, X0, u, T_OUT, Q_SOL)
    hi = U_MAX[:, None, :].expand(1, T, 2)
    x2, u2 = enforce_floor(PARAMS, X0, T_OUT, Q_SOL, x, u, one(float(x.min()) - 0.1), hi)
    assert x2 is x and u2 is u


def test_simulated_mpc_keeps_a_house_above_its_floor_in_closed_loop() -> None:
    """The simulator's MPC (plain and with an hourly tariff) takes the house's floor: with
    discomfort nearly free the house goes cold without it, and holds the floor with it
    (a house that is its own model, so the plan is what happens)."""
    from dataclasses import replace

    from controller.kpis import CostWeights
    from controller.sim.controllers import simulate_controller
    from controller.sim.house import SimulatorOptions, load_house
    from controller.sim.tariffs import load_tariff
    from controller.sim.weather import load_weather

    base = replace(
        load_house(None),
        simulator=SimulatorOptions(),
        theta_cost={"O": 1e-3, "R1": 1.0, "R2": 1.0},
    )
    year = load_weather("greensboro")
    day_night = CostWeights(w_e=load_tariff("day-night", 0.15))
    for weights in (CostWeights(), day_night):
        free = simulate_controller("mpc", replace(base, min_indoor_c=-100.0), year, 11, 2, weights)
        floored = simulate_controller("mpc", replace(base, min_indoor_c=17.0), year, 11, 2, weights)
        assert float(free.t_in_c.min()) < 16.0
        # The plan holds the floor at the end of each hour; within an hour the true
        # outdoor temperature departs from the hour's mean the plan used.
        assert float(floored.t_in_c.min()) >= 17.0 - 0.1
