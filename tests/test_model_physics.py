"""The 2R1C physics (controller/model/thermal.py) and its parameterisations.

The exact ZOH discretisation is checked against a fine-step numerical integration of the
continuous Eq. 3 with inputs held over each step, by scipy's adaptive integrator and by a
fixed-step RK4 at 1-minute steps.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from scipy.integrate import solve_ivp
from torch import Tensor

from controller import (
    BoundedParameterisation,
    ConstantCop,
    ParamBounds,
    StaffellCop,
    ThermalParams,
    UnconstrainedParameterisation,
    discretise,
    rollout,
    simulate_hours,
)

DT = torch.float64
# One hour of mild weather for every building: (B, 1) outdoor °C and irradiance W/m².
FLAT = (torch.full((32, 1), 5.0, dtype=DT), torch.full((32, 1), 100.0, dtype=DT))


def random_params(B: int, seed: int) -> ThermalParams:
    """θ_state drawn inside the default physical bounds (log-uniform for C and the Rs)."""
    g = torch.Generator().manual_seed(seed)
    low, high = ParamBounds().low_high(DT)
    frac = torch.rand(B, 6, generator=g, dtype=DT)
    values = low + (high - low) * frac
    values[:, :3] = torch.exp(low[:3].log() + (high[:3].log() - low[:3].log()) * frac[:, :3])
    return ThermalParams.from_tensor(values)


def forcing(B: int, T: int, seed: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    x0 = 15 + 8 * torch.rand(B, generator=g, dtype=DT)
    t_out = -10 + 25 * torch.rand(B, T, generator=g, dtype=DT)
    q_sol = 800 * torch.rand(B, T, generator=g, dtype=DT)
    u = torch.stack(
        [4 * torch.rand(B, T, generator=g, dtype=DT), 6 * torch.rand(B, T, generator=g, dtype=DT)],
        -1,
    )
    return x0, t_out, q_sol, u


def drive(row: dict[str, float], cop: float, t_out: float, q_sol: float, u: np.ndarray) -> float:
    """c in Eq. 3 written as dT/dt = a·T + c, with a = −(1/R_m + 1/R_out)/C (1/h)."""
    heat = cop * u[0] + row["eta"] * u[1] + row["alpha"] * q_sol / 1000.0
    return (row["T_m"] / row["R_m"] + t_out / row["R_out"] + heat) / row["C"]


@pytest.mark.parametrize("dt_h", [1.0, 0.25])
def test_zoh_matches_adaptive_integration(dt_h: float) -> None:
    B, T = 6, 8
    params = random_params(B, seed=1)
    x0, t_out, q_sol, u = forcing(B, T, seed=2)
    cop_model = StaffellCop()
    cop = cop_model(t_out).numpy()
    exact = simulate_hours(params, x0, u, t_out, q_sol, dt_h, cop_model).numpy()
    for i, row in enumerate(params.to_dicts()):
        a = -(1 / row["R_m"] + 1 / row["R_out"]) / row["C"]
        x = float(x0[i])
        for k in range(T):
            c = drive(row, cop[i, k], float(t_out[i, k]), float(q_sol[i, k]), u[i, k].numpy())
            sol = solve_ivp(
                lambda _t, y, a=a, c=c: a * y + c,
                (0.0, dt_h),
                [x],
                method="Radau",
                rtol=1e-11,
                atol=1e-11,
            )
            x = float(sol.y[0, -1])
            assert exact[i, k] == pytest.approx(x, abs=1e-7)


def test_zoh_matches_rk4_at_one_minute_steps() -> None:
    B, T = 16, 24
    params = random_params(B, seed=3)
    # Stiff corners (tiny C with a small R_m) need steps far below a minute for RK4; keep
    # the time constant above 10 minutes so a 1-minute RK4 is accurate to ~1e-7.
    keep = params.C * params.R_m * params.R_out / (params.R_m + params.R_out) > 1 / 6
    params = params.select(keep.nonzero()[:, 0])
    B = params.batch_size
    assert B >= 4
    x0, t_out, q_sol, u = forcing(B, T, seed=4)
    cop = ConstantCop(2.7)
    exact = simulate_hours(params, x0, u, t_out, q_sol, 1.0, cop).numpy()
    p = {k: np.array([row[k] for row in params.to_dicts()]) for k in params.to_dicts()[0]}
    a = -(1 / p["R_m"] + 1 / p["R_out"]) / p["C"]
    x = x0.numpy().copy()
    h = 1.0 / 60.0
    for k in range(T):
        heat = 2.7 * u[:, k, 0].numpy() + p["eta"] * u[:, k, 1].numpy()
        heat = heat + p["alpha"] * q_sol[:, k].numpy() / 1000.0
        c = (p["T_m"] / p["R_m"] + t_out[:, k].numpy() / p["R_out"] + heat) / p["C"]
        for _ in range(60):
            k1 = a * x + c
            k2 = a * (x + 0.5 * h * k1) + c
            k3 = a * (x + 0.5 * h * k2) + c
            k4 = a * (x + h * k3) + c
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        assert_allclose(exact[:, k], x, atol=1e-6)


def test_more_heat_pump_power_never_lowers_temperature() -> None:
    B, T = 64, 24
    params = random_params(B, seed=5)
    x0, t_out, q_sol, u = forcing(B, T, seed=6)
    dyn = discretise(params, t_out, q_sol)
    assert bool((dyn.Bu > 0).all()) and bool((dyn.A > 0).all())
    base = rollout(dyn, x0, u)
    g = torch.Generator().manual_seed(7)
    for column in (0, 1):
        more = u.clone()
        more[..., column] += 2 * torch.rand(B, T, generator=g, dtype=DT)
        raised = rollout(dyn, x0, more)
        assert bool((raised >= base).all())
        assert bool((raised[:, 0] > base[:, 0]).all())


def test_bounded_parameterisation_stays_inside_after_gradient_steps() -> None:
    bounds = ParamBounds()
    param = BoundedParameterisation(bounds)
    B = 32
    raw = param.to_raw(random_params(B, seed=8)).requires_grad_()
    g = torch.Generator().manual_seed(10)
    # Half the buildings are pushed steadily one way (towards a bound), the rest at random.
    steady = torch.randn(B, 6, generator=g, dtype=DT).sign() * (torch.arange(B) < B // 2)[:, None]
    optimiser = torch.optim.SGD([raw], lr=2.0)
    for _ in range(1000):
        params = param.to_params(raw)
        push = steady + torch.randn(B, 6, generator=g, dtype=DT) * 10
        loss = (push * params.stack()).sum() + (discretise(params, *FLAT).f ** 2).sum()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        assert bool(bounds.contains(param.to_params(raw.detach())).all())
    assert bool(torch.isfinite(raw).all())
    # The steady half really did reach (within 1 % of) its bounds.
    low, high = bounds.low_high(DT)
    final = param.to_params(raw.detach()).stack()[: B // 2]
    near = torch.minimum(final - low, high - final) < 0.01 * (high - low)
    assert float(near.double().mean()) > 0.5


def test_bounded_parameterisation_round_trips() -> None:
    param = BoundedParameterisation()
    params = random_params(32, seed=11)
    again = param.to_params(param.to_raw(params))
    assert_allclose(again.stack().numpy(), params.stack().numpy(), rtol=1e-9)
    raw = torch.randn(32, 6, generator=torch.Generator().manual_seed(12), dtype=DT) * 3
    assert_allclose(param.to_raw(param.to_params(raw)).numpy(), raw.numpy(), atol=1e-8)


def _fit_eta_to_impossible_data(
    param: BoundedParameterisation | UnconstrainedParameterisation,
) -> Tensor:
    """Fit only η to data whose backup heater *cools* (η = −0.5): the paper's failure."""
    truth = random_params(4, seed=13)
    x0, t_out, q_sol, u = forcing(4, 12, seed=14)
    observed = simulate_hours(
        ThermalParams(
            truth.C, truth.R_m, truth.R_out, truth.T_m, -0.5 * torch.ones(4, dtype=DT), truth.alpha
        ),
        x0,
        u,
        t_out,
        q_sol,
    )
    start = ThermalParams(
        truth.C, truth.R_m, truth.R_out, truth.T_m, 0.9 * torch.ones(4, dtype=DT), truth.alpha
    )
    raw = param.to_raw(start).clone().requires_grad_()
    only_eta = torch.zeros(6, dtype=DT)
    only_eta[4] = 1.0
    optimiser = torch.optim.Adam([raw], lr=0.05)
    for _ in range(300):
        x = simulate_hours(param.to_params(raw), x0, u, t_out, q_sol)
        optimiser.zero_grad()
        ((x - observed) ** 2).mean().backward()
        assert raw.grad is not None
        raw.grad *= only_eta
        optimiser.step()
    return param.to_params(raw.detach()).eta


def test_unconstrained_parameterisation_lets_eta_go_negative() -> None:
    eta = _fit_eta_to_impossible_data(UnconstrainedParameterisation())
    assert bool((eta < 0).all())
    assert_allclose(eta.numpy(), -0.5, atol=0.05)
    bounded = _fit_eta_to_impossible_data(BoundedParameterisation())
    low, _ = ParamBounds().ranges["eta"]
    assert bool((bounded >= low).all()) and bool((bounded < low + 0.05).all())
