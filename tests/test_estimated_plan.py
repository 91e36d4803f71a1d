"""Planning from the estimated state: the exact reduction and offset-free closed loop."""

from __future__ import annotations

import numpy as np
import torch
from numpy.testing import assert_allclose

from controller.agent.estimated_plan import equivalent_problem, plan_estimated
from controller.agent.hourly import AgentModel, hour_problem
from controller.learning import CalibrationState
from controller.learning.data import HourlyData
from controller.learning.two_node import (
    Estimate,
    FilterConfig,
    TwoNodeParams,
    discretise_two_node,
    estimate_now,
    rollout_two_node,
)
from controller.model.cop import StaffellCop
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import discretise

COP = StaffellCop()
F64 = torch.float64


def _two(c_m: float | None, **over: float) -> TwoNodeParams:
    base = {"C": 2.5, "R_m": 1.2, "R_out": 5.0, "T_m": 19.0, "eta": 0.97, "alpha": 2.0}
    base.update(over)
    inv = torch.tensor([0.0 if c_m is None else 1.0 / c_m], dtype=F64)
    return TwoNodeParams(ThermalParams.from_dicts([base]), inv)


def _estimate(mass: float, d: float) -> Estimate:
    t = torch.tensor([mass], dtype=F64)
    z = torch.zeros(1, dtype=F64)
    return Estimate(t_mass_c=t, d_kw=torch.tensor([d], dtype=F64), t_mass_std_c=z, d_std_kw=z)


def _forecast(T: int, offset_h: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    hours = np.arange(offset_h, offset_h + T)
    t_out = -3.0 + 4.0 * np.sin(2 * np.pi * hours / 24)
    q_sol = np.clip(300 * np.sin(2 * np.pi * (hours - 7) / 24), 0, None)
    return torch.tensor(t_out, dtype=F64)[None], torch.tensor(q_sol, dtype=F64)[None]


def test_equivalent_2r1c_reproduces_the_two_node_air_row() -> None:
    params = _two(60.0)
    t_out, q_sol = _forecast(24)
    problem = hour_problem(
        torch.tensor([20.0], dtype=F64), t_out, q_sol, torch.full((1, 24), 21.0, dtype=F64),
        torch.tensor([[3.0, 6.0]], dtype=F64),
    )  # fmt: skip
    est = _estimate(18.0, 0.4)
    rng = np.random.default_rng(1)
    u = torch.tensor(rng.uniform(0, 2, (1, 24, 2)), dtype=F64)
    dyn = discretise_two_node(params, t_out, q_sol, 1.0, COP)
    z = rollout_two_node(dyn, torch.tensor([[20.0, 18.0]], dtype=F64), u, est.d_kw)
    mass = torch.cat([torch.tensor([[18.0]], dtype=F64), z[:, :-1, 1]], dim=1)
    eq, eq_problem = equivalent_problem(params, est, problem, mass, 1.0, COP)
    lin = discretise(eq, eq_problem.t_out_c, eq_problem.q_sol_wm2, 1.0, COP)
    x, xs = torch.tensor([20.0], dtype=F64), []
    for k in range(24):
        x = lin.A[:, k] * x + (lin.Bu[:, k] * u[:, k]).sum(-1) + lin.f[:, k]
        xs.append(x)
    assert_allclose(torch.stack(xs, 1).numpy(), z[..., 0].numpy(), rtol=1e-11)
    # The 2R1C (1/C_m = 0) maps onto itself.
    two = TwoNodeParams.two_r_one_c(params.base)
    eq1, _ = equivalent_problem(two, est, problem, mass, 1.0, COP)
    for name in ("C", "R_m", "R_out", "eta"):
        assert_allclose(getattr(eq1, name).numpy(), getattr(params.base, name).numpy(), rtol=1e-10)


def test_plan_predicts_with_the_two_node_model() -> None:
    params = _two(40.0)
    t_out, q_sol = _forecast(24)
    problem = hour_problem(
        torch.tensor([19.0], dtype=F64), t_out, q_sol, torch.full((1, 24), 21.0, dtype=F64),
        torch.tensor([[3.0, 6.0]], dtype=F64),
    )  # fmt: skip
    cost = CostParams.create(O=1.0, R1=0.05, R2=1.0)
    model = AgentModel(params.base, CalibrationState.start(cost))
    est = _estimate(17.0, 0.2)
    result = plan_estimated(model, params, est, problem, cop=COP)
    dyn = discretise_two_node(params, t_out, q_sol, 1.0, COP)
    z = rollout_two_node(dyn, torch.tensor([[19.0, 17.0]], dtype=F64), result.u_kw, est.d_kw)
    assert_allclose(result.x_c.numpy(), z[..., 0].numpy(), rtol=1e-12)
    assert float(result.x_c[0, -1]) > 20.5  # it heats to the target
    assert bool((result.u_kw >= -1e-9).all()) and bool((result.u_kw[..., 0] <= 3 + 1e-9).all())


def _closed_loop(c_m: float | None, filter_config: FilterConfig, hours: int = 96) -> np.ndarray:
    """Indoor temperature of a true house whose model has R_out 20 % too low and misses
    0.7 kW of internal gains, under the estimated-state MPC with a 21 °C target."""
    truth = _two(c_m)
    model_params = _two(c_m, R_out=4.0)
    true_gain = torch.tensor([0.7], dtype=F64)
    t_all, q_all = _forecast(hours + 24)
    true_dyn = discretise_two_node(truth, t_all, q_all, 1.0, COP)
    cost = CostParams.create(O=1.0, R1=0.01, R2=1.0)
    model = AgentModel(model_params.base, CalibrationState.start(cost))
    rng = np.random.default_rng(0)
    z = torch.tensor([[19.0, 19.0]], dtype=F64)
    t_in: list[float] = []
    u_hist: list[list[float]] = []
    u_max = torch.tensor([[3.0, 6.0]], dtype=F64)
    for k in range(hours):
        t_in.append(float(z[0, 0]) + float(rng.normal(0, 0.03)))
        start = max(0, k - 48)
        if k > start:
            data = HourlyData.create(
                t_in_c=torch.tensor(t_in[start:k], dtype=F64)[None],
                t_out_c=t_all[:, start:k], q_sol_wm2=q_all[:, start:k],
                u_kw=torch.tensor(u_hist[start:k], dtype=F64)[None],
            )  # fmt: skip
            est = estimate_now(model_params, data, filter_config, cop=COP)
        else:
            est = _estimate(19.0, 0.0)
        problem = hour_problem(
            torch.tensor([t_in[-1]], dtype=F64), t_all[:, k : k + 24], q_all[:, k : k + 24],
            torch.full((1, 24), 21.0, dtype=F64), u_max,
        )  # fmt: skip
        u = plan_estimated(model, model_params, est, problem, cop=COP).u_kw[:, 0]
        u_hist.append(u[0].tolist())
        z = true_dyn.step(z, k, u, true_gain)
    return np.array(t_in)


def test_offset_free_tracking_removes_a_constant_model_error() -> None:
    late = slice(48, None)
    with_d = float(np.mean(_closed_loop(None, FilterConfig())[late]) - 21.0)
    without = float(np.mean(_closed_loop(None, FilterConfig(disturbance=False))[late]) - 21.0)
    assert abs(with_d) < 0.1
    assert abs(without) > 0.3


def test_offset_free_tracking_with_the_mass_node() -> None:
    # The estimated mass temperature alone would absorb part of the error; with the
    # disturbance state the mass estimate stays physical and the offset goes.
    offset = float(np.mean(_closed_loop(30.0, FilterConfig())[48:]) - 21.0)
    assert abs(offset) < 0.1
