"""One-sided discomfort on away hours (controller.solver.one_sided, agent_home, reward_eq7):
the plan against an independent solver of the convex problem, the Eq. 7 term, and the
pre-heat for the return in the agent's plan."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from numpy.typing import NDArray
from scipy.optimize import minimize

from controller.agent import hourly as agent
from controller.learning import CalibrationState, RewardWeights, initial_cost_guess
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import LinearDynamics, simulate_hours
from controller.mpc import solve_tracking_qp
from controller.reward import reward_eq7
from controller.solver.one_sided import TrackingSolve, one_sided_objective, solve_one_sided

F64 = torch.float64


def _random_problem(seed: int, B: int = 3, T: int = 12) -> dict[str, torch.Tensor]:
    rng = np.random.default_rng(seed)

    def t(lo: float, hi: float, *shape: int) -> torch.Tensor:
        return torch.tensor(rng.uniform(lo, hi, shape), dtype=F64)

    return {
        "A": t(0.75, 0.97, B, T), "Bu": t(0.1, 0.8, B, T, 2), "f": t(-0.5, 1.5, B, T),
        "x0": t(15.0, 22.0, B), "r": t(14.0, 22.0, B, T), "O": t(0.5, 20.0, B),
        "R": t(0.05, 1.0, B, 2), "s": t(-0.3, 0.3, B, T, 2), "hi": t(0.5, 5.0, B, T, 2),
        "away": torch.tensor(rng.uniform(size=(B, T)) < 0.6),
    }  # fmt: skip


def _reference(p: dict[str, torch.Tensor], b: int) -> NDArray[np.float64]:
    """u (T, 2) minimising J by L-BFGS-B on the condensed problem (exact gradient by the
    adjoint of the dynamics), independent of the box QP."""
    A, Bu, f = p["A"][b].numpy(), p["Bu"][b].numpy(), p["f"][b].numpy()
    r, away, s = p["r"][b].numpy(), p["away"][b].numpy(), p["s"][b].numpy()
    O, R, x0 = float(p["O"][b]), p["R"][b].numpy(), float(p["x0"][b])  # noqa: E741
    T = A.shape[0]

    def fun(flat: NDArray[np.float64]) -> tuple[float, NDArray[np.float64]]:
        u = flat.reshape(T, 2)
        x, prev = np.empty(T), x0
        for k in range(T):
            prev = A[k] * prev + Bu[k] @ u[k] + f[k]
            x[k] = prev
        e = np.where(away, np.minimum(x - r, 0.0), x - r)
        value = 0.5 * O * (e**2).sum() + 0.5 * (R * u**2).sum() + (s * u).sum()
        grad, lam = np.empty((T, 2)), 0.0
        for k in reversed(range(T)):
            lam = O * e[k] + (A[k + 1] * lam if k + 1 < T else 0.0)
            grad[k] = Bu[k] * lam + R * u[k] + s[k]
        return value, grad.ravel()

    bounds = [(0.0, float(h)) for h in p["hi"][b].numpy().ravel()]
    opts = {"ftol": 1e-16, "gtol": 1e-12, "maxiter": 20000, "maxfun": 40000}
    res = minimize(fun, np.zeros(2 * T), jac=True, bounds=bounds, method="L-BFGS-B", options=opts)
    return res.x.reshape(T, 2)


def _solver(
    p: dict[str, torch.Tensor],
) -> tuple[TrackingSolve, Callable[[torch.Tensor, torch.Tensor], torch.Tensor]]:
    dynamics = LinearDynamics(p["A"], p["Bu"], p["f"])
    cost = CostParams(O=p["O"], R1=p["R"][:, 0], R2=p["R"][:, 1])
    lo = torch.zeros_like(p["hi"])

    def solve(
        target: torch.Tensor, u0: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor, int]:
        sol = solve_tracking_qp(
            dynamics, p["x0"], cost, target, lo, p["hi"], u_lin=p["s"], u_init=u0
        )
        return sol.x, sol.u, sol.iterations

    def objective(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return one_sided_objective(x, u, p["r"], p["away"], p["O"], p["R"], p["s"])

    return solve, objective


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("safeguarded", [True, False])
def test_plan_matches_an_independent_solver_of_the_one_sided_problem(
    seed: int, safeguarded: bool
) -> None:
    p = _random_problem(seed)
    solve, objective = _solver(p)
    res = solve_one_sided(solve, p["r"], p["away"], objective=objective if safeguarded else None)
    assert res.converged and res.passes <= 10
    for b in range(p["r"].shape[0]):
        assert_allclose(res.u[b].numpy(), _reference(p, b), atol=2e-4)
    # The answer differs from the symmetric tracking plan wherever away steps are warm.
    x_sym, u_sym, _ = solve(p["r"], None)
    warm = p["away"] & (x_sym > p["r"] + 0.05)
    assert bool(warm.any())
    assert float((res.u - u_sym).abs().max()) > 1e-2
    assert bool((objective(res.x, res.u) <= objective(x_sym, u_sym) + 1e-9).all())


def test_without_away_steps_it_is_the_tracking_plan() -> None:
    p = _random_problem(7)
    solve, _ = _solver(p)
    res = solve_one_sided(solve, p["r"], torch.zeros_like(p["away"]))
    _x, u, _ = solve(p["r"], None)
    assert res.passes == 0
    assert_allclose(res.u.numpy(), u.numpy(), atol=1e-12)


def test_plain_mm_passes_never_increase_the_objective() -> None:
    """The surrogate majorizes J (module docstring): each MM pass is no worse."""
    p = _random_problem(3)
    solve, objective = _solver(p)
    x, u, _ = solve(p["r"], None)
    values = [objective(x, u)]
    for _ in range(8):
        x, u, _ = solve(torch.where(p["away"], torch.maximum(p["r"], x), p["r"]), u)
        values.append(objective(x, u))
    v = torch.stack(values)
    assert bool((v[1:] <= v[:-1] + 1e-10).all())
    assert bool((v[-1] < v[0] - 1e-6).any())


def test_reward_below_only_charges_only_the_cold_side() -> None:
    x = torch.tensor([[20.0, 14.0, 19.0, 22.5]], dtype=F64)
    target = torch.tensor([[15.0, 15.0, 21.0, 21.0]], dtype=F64)
    u = torch.zeros(1, 4, 2, dtype=F64)
    below = torch.tensor([[True, True, False, False]])
    got = reward_eq7(x, u, target, w_c=1.0, w_d=0.0, below_only=below, band_c=0.5)
    # step 0: warm while away (0), 1: cold by 1 (-0.5 in the band), 2: 2-0.5, 3: 1.5-0.5
    assert float(got[0]) == pytest.approx(-(0.5 + 1.5 + 1.0))
    plain = reward_eq7(x, u, target, w_c=1.0, w_d=0.0, band_c=0.5)
    assert float(plain[0]) == pytest.approx(-(4.5 + 0.5 + 1.5 + 1.0))
    with pytest.raises(ValueError, match="below_only"):
        reward_eq7(x, u, target, below_only=below[:, :2])


# -- the agent's plan: pre-heat for the return -------------------------------------------
T = 24
U_MAX = torch.tensor([[3.0, 6.0]], dtype=F64)
PARAMS = ThermalParams.from_dicts([dict(C=3.0, R_m=1.5, R_out=4.0, T_m=20.0, eta=0.99, alpha=3.0)])
T_OUT = (2.0 + 3.0 * torch.sin(torch.arange(T, dtype=F64) / T * 2 * np.pi))[None]
Q_SOL = torch.zeros(1, T, dtype=F64)
RETURN = 14  # steps 0..13 end while away; step 14 ends at the return (comfort step)
AWAY_C, COMFORT_C = 15.0, 21.0


def _plan(away_steps: torch.Tensor | None, w_c: float = 2.0) -> agent.HourPlan:
    cost = initial_cost_guess(RewardWeights(w_c=w_c), U_MAX)
    model = agent.AgentModel(PARAMS, CalibrationState.start(cost))
    target = torch.tensor([[AWAY_C] * RETURN + [COMFORT_C] * (T - RETURN)], dtype=F64)
    problem = agent.hour_problem(
        torch.tensor([19.0], dtype=F64), T_OUT, Q_SOL, target, U_MAX,
        w_c=torch.tensor([w_c], dtype=F64), away_steps=away_steps,
    )  # fmt: skip
    return agent.plan(model, problem)


def test_the_plan_pre_heats_for_the_return_and_coasts_while_away() -> None:
    away = torch.zeros(1, T, dtype=torch.bool)
    away[0, :RETURN] = True
    one_sided = _plan(away)
    symmetric = _plan(None)
    x1, x0 = one_sided.x_c[0], symmetric.x_c[0]
    # At the return the one-sided plan is near the comfort target, the symmetric far below.
    assert abs(float(x1[RETURN]) - COMFORT_C) <= 0.5
    assert float(x1[RETURN]) > float(x0[RETURN]) + 0.5
    # It never dips below the away target, and its x is the model's response to its u.
    assert float(x1[:RETURN].min()) >= AWAY_C - 1e-6
    ref = simulate_hours(PARAMS, torch.tensor([19.0], dtype=F64), one_sided.u_kw, T_OUT, Q_SOL)
    assert_allclose(x1.numpy(), ref[0].numpy(), atol=1e-6)
    # Spread over the away hours instead of a late burst: a lower peak, and a better
    # Eq. 7 reward scored one-sidedly on the away hours.
    assert float(one_sided.u_kw.sum(-1).max()) < 0.6 * float(symmetric.u_kw.sum(-1).max())
    target = torch.tensor([[AWAY_C] * RETURN + [COMFORT_C] * (T - RETURN)], dtype=F64)

    def score(p: agent.HourPlan) -> float:
        return float(reward_eq7(p.x_c, p.u_kw, target, w_c=2.0, below_only=away)[0])

    assert score(one_sided) > score(symmetric)


def test_a_batch_with_one_home_away_plans_each_as_alone() -> None:
    away = torch.zeros(1, T, dtype=torch.bool)
    away[0, :RETURN] = True
    cost = initial_cost_guess(RewardWeights(w_c=2.0), U_MAX)
    model = agent.AgentModel(PARAMS, CalibrationState.start(cost))
    target = torch.tensor([[AWAY_C] * RETURN + [COMFORT_C] * (T - RETURN)], dtype=F64)

    def problem(x0: float, steps: torch.Tensor) -> agent.HourProblem:
        return agent.hour_problem(
            torch.tensor([x0], dtype=F64), T_OUT, Q_SOL, target, U_MAX, away_steps=steps
        )

    alone = [problem(19.0, away), problem(17.0, torch.zeros_like(away)), problem(20.0, away)]
    both = agent.stack_problems(alone)
    batch_model = agent.AgentModel(
        ThermalParams.from_tensor(PARAMS.stack().expand(3, -1)),
        CalibrationState.start(initial_cost_guess(RewardWeights(w_c=2.0), U_MAX.expand(3, -1))),
    )
    together = agent.plan(batch_model, both)
    for b, p in enumerate(alone):
        single = agent.plan(model, p)
        assert_allclose(together.u_kw[b].numpy(), single.u_kw[0].numpy(), atol=1e-6)
