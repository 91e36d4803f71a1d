"""The differentiable MPC on its own: optimality (KKT, an independent bounded least-squares
solve), implicit gradients (gradcheck), warm starts, failures and input validation."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from scipy.optimize import lsq_linear
from torch import Tensor

from controller import (
    ConstantCop,
    CostParams,
    LinearDynamics,
    MpcConvergenceError,
    discretise,
    rollout,
    solve_tracking_qp,
)
from controller.solver import thresholds
from tests.helpers.mpc import DT, Case, T, random_case, solve_case


def dense_qp(
    dyn: LinearDynamics, x0: Tensor, cost: CostParams, target: Tensor, u_lin: Tensor | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Condensed H (B,2T,2T), q (B,2T), G (B,T,2T), h (B,T), built by plain loops in numpy."""
    A, Bu, f = dyn.A.detach().numpy(), dyn.Bu.detach().numpy(), dyn.f.detach().numpy()
    B, n = A.shape
    G = np.zeros((B, n, 2 * n))
    h = np.zeros((B, n))
    for i in range(B):
        x = float(x0[i])
        for k in range(n):
            x = A[i, k] * x + f[i, k]
            h[i, k] = x
            for j in range(k + 1):
                gain = np.prod(A[i, j + 1 : k + 1])
                G[i, k, 2 * j : 2 * j + 2] = gain * Bu[i, j]
    o_w = cost.O.detach().numpy()
    R = np.stack([cost.R1.detach().numpy(), cost.R2.detach().numpy()], 1)
    s = np.zeros((B, 2 * n)) if u_lin is None else u_lin.detach().numpy().reshape(B, -1)
    H = o_w[:, None, None] * np.einsum("bki,bkj->bij", G, G)
    H += np.stack([np.diag(np.tile(R[i], n)) for i in range(B)])
    q = o_w[:, None] * np.einsum("bki,bk->bi", G, h - target.detach().numpy()) + s
    return H, q, G, h


def test_solution_satisfies_kkt_conditions() -> None:
    case = random_case(12, seed=1)
    u_lin = 0.3 * torch.randn(12, T, 2, generator=torch.Generator().manual_seed(3), dtype=DT)
    sol = solve_case(case, u_lin=u_lin)
    dyn = discretise(case.params, case.t_out, case.q_sol)
    H, q, G, h = dense_qp(dyn, case.x0, case.cost, case.target, u_lin)
    u = sol.u.numpy().reshape(12, -1)
    lo = np.broadcast_to(case.lo.numpy()[:, None, :], (12, T, 2)).reshape(12, -1)
    hi = np.broadcast_to(case.hi.numpy()[:, None, :], (12, T, 2)).reshape(12, -1)
    grad = np.einsum("bij,bj->bi", H, u) + q
    scale = 1e-8 * (1 + np.abs(q).max())
    assert np.all(u >= lo) and np.all(u <= hi)
    at_lo, at_hi = u <= lo, u >= hi
    free = ~(at_lo | at_hi)
    assert free.any() and (at_lo | at_hi).any()
    assert np.abs(grad[free]).max() < scale
    assert grad[at_lo & ~at_hi].min() > -scale
    assert grad[at_hi & ~at_lo].max() < scale
    # x is the model's own rollout of u, which is G u + h.
    assert_allclose(sol.x.numpy(), np.einsum("bki,bi->bk", G, u) + h, atol=1e-10)
    assert_allclose(sol.x.numpy(), rollout(dyn, case.x0, sol.u).numpy(), atol=1e-10)


def test_solution_matches_bounded_least_squares() -> None:
    """An independent solver: scipy's BVLS on the stacked least-squares form of Eq. 2."""
    case = random_case(6, seed=2)
    case.hi = case.hi[:, None, :] * (0.5 + torch.rand(6, T, 2, dtype=DT))
    sol = solve_case(case)
    dyn = discretise(case.params, case.t_out, case.q_sol)
    _, _, G, h = dense_qp(dyn, case.x0, case.cost, case.target)
    cost: CostParams = case.cost
    for i in range(6):
        o = float(cost.O[i]) ** 0.5
        r = np.sqrt(np.tile([float(cost.R1[i]), float(cost.R2[i])], T))
        lhs = np.vstack([o * G[i], np.diag(r)])
        rhs = np.concatenate([o * (case.target[i].numpy() - h[i]), np.zeros(2 * T)])
        bounds = (np.zeros(2 * T), case.hi[i].numpy().reshape(-1))
        ref = lsq_linear(lhs, rhs, bounds=bounds, method="bvls", tol=1e-14)
        assert_allclose(sol.u[i].numpy().reshape(-1), ref.x, atol=1e-7)


def _linear_case(B: int, n: int, seed: int) -> tuple[Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    A = 0.5 + 0.4 * torch.rand(B, n, generator=g, dtype=DT)
    Bu = torch.stack(
        [
            0.4 + 0.3 * torch.rand(B, n, generator=g, dtype=DT),
            0.2 + 0.1 * torch.rand(B, n, generator=g, dtype=DT),
        ],
        -1,
    )
    f = 2.0 + torch.rand(B, n, generator=g, dtype=DT)
    x0 = 18 + torch.rand(B, generator=g, dtype=DT)
    o_w = 1 + torch.rand(B, generator=g, dtype=DT)
    R1 = 0.5 + torch.rand(B, generator=g, dtype=DT)
    R2 = 1.0 + torch.rand(B, generator=g, dtype=DT)
    target = 21 + torch.rand(B, n, generator=g, dtype=DT)
    u_lin = 0.1 * torch.randn(B, n, 2, generator=g, dtype=DT)
    return A, Bu, f, x0, o_w, R1, R2, target, u_lin


def _solver(lo: Tensor, hi: Tensor) -> Callable[..., tuple[Tensor, Tensor]]:
    def run(*args: Tensor) -> tuple[Tensor, Tensor]:
        A, Bu, f, x0, o_w, R1, R2, target, u_lin, lo_, hi_ = args
        sol = solve_tracking_qp(
            LinearDynamics(A, Bu, f), x0, CostParams(o_w, R1, R2), target, lo_, hi_, u_lin=u_lin
        )
        return sol.x, sol.u

    return run


def test_gradcheck_interior_solution() -> None:
    inputs = _linear_case(2, 5, seed=4)
    lo = torch.full((2, 2), -100.0, dtype=DT)
    hi = torch.full((2, 2), 100.0, dtype=DT)
    _, u = _solver(lo, hi)(*inputs, lo, hi)
    assert bool(((u > lo[:, None] + 1) & (u < hi[:, None] - 1)).all())
    args = tuple(t.clone().requires_grad_() for t in inputs)
    assert torch.autograd.gradcheck(_solver(lo, hi), (*args, lo, hi), eps=1e-6, atol=1e-6)


def test_gradcheck_with_bounds_strictly_active() -> None:
    """The heat pump saturates at its (time-varying) limit throughout; the backup heater
    sits on its lower bound at some steps and strictly inside at others."""
    inputs = list(_linear_case(2, 5, seed=5))
    inputs[7] = inputs[7] + 3.0  # a demanding target
    lo = torch.zeros(2, 5, 2, dtype=DT)
    hi = torch.stack(
        [0.8 + 0.2 * torch.rand(2, 5, dtype=DT), torch.full((2, 5), 50.0, dtype=DT)], -1
    )
    inputs[5] = torch.tensor([0.01, 0.01], dtype=DT)  # cheap heat pump: it wants more
    _, u = _solver(lo, hi)(*inputs, lo, hi)
    assert bool((u[..., 0] == hi[..., 0]).all())
    # A margin so that gradcheck's perturbations cannot switch the active set.
    free = (u > lo + 1e-3) & (u < hi - 1e-3)
    at_bound = (u == lo) | (u == hi)
    assert bool((free | at_bound).all())
    assert bool(free[..., 1].any())
    args = [t.clone().requires_grad_() for t in inputs]
    bounds = [lo.clone().requires_grad_(), hi.clone().requires_grad_()]
    assert torch.autograd.gradcheck(_solver(lo, hi), (*args, *bounds), eps=1e-6, atol=1e-6)


def test_warm_start_same_plan_fewer_iterations() -> None:
    """Receding horizon: the previous hour's plan shifted by one step warm-starts the next."""
    case = random_case(32, seed=6, T=T + 1)
    first = solve_case(case.horizon(0, T))
    later = replace(case.horizon(1, T + 1), x0=first.x[:, 0])
    cold = solve_case(later)
    shifted = torch.cat([first.u[:, 1:], first.u[:, -1:]], 1)
    warm = solve_case(later, u_init=shifted)
    assert_allclose(warm.u.numpy(), cold.u.numpy(), atol=1e-9)
    assert_allclose(warm.x.numpy(), cold.x.numpy(), atol=1e-9)
    assert warm.iterations < cold.iterations
    assert solve_case(later, u_init=cold.u).iterations == 0


def test_too_few_iterations_raise_typed_error() -> None:
    case = random_case(16, seed=7)
    needed = solve_case(case).iterations
    assert needed >= 2
    with pytest.raises(MpcConvergenceError) as info:
        solve_case(case, max_iter=needed - 1)
    assert info.value.iterations == needed - 1
    assert info.value.n_unconverged >= 1
    assert info.value.residual > 0


@pytest.mark.parametrize("B", [12, 80])
def test_all_linear_algebra_paths_agree(B: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Tiny batches use the condensed Hessian, small ones dense recursions, large ones
    loops over the horizon and drop converged buildings: the same answer throughout."""
    case = random_case(B, seed=8)
    cost: CostParams = case.cost

    def solve_with_grad() -> tuple[Tensor, ...]:
        o_w = cost.O.clone().requires_grad_()
        params = replace(case.params, C=case.params.C.clone().requires_grad_())
        sol = solve_case(replace(case, params=params, cost=CostParams(o_w, cost.R1, cost.R2)))
        loss = (sol.x**2).sum() + (sol.u * torch.arange(2.0, dtype=DT)).sum()
        return (sol.x.detach(), sol.u.detach(), *torch.autograd.grad(loss, (o_w, params.C)))

    default = solve_with_grad()
    monkeypatch.setattr(thresholds, "SMALL_BATCH", 0)
    structured = solve_with_grad()
    monkeypatch.setattr(thresholds, "DENSE_CHAIN_MAX_BATCH", 0)
    monkeypatch.setattr(thresholds, "SHRINK_MIN_BATCH", 1)
    recursive = solve_with_grad()
    for other in (structured, recursive):
        for a, b in zip(default, other, strict=True):
            assert_allclose(a.numpy(), b.numpy(), rtol=1e-9, atol=1e-9)


def test_float32_close_to_float64() -> None:
    case64 = random_case(16, seed=9)
    case32 = random_case(16, seed=9, dtype=torch.float32)
    sol64, sol32 = solve_case(case64), solve_case(case32)
    assert sol32.u.dtype == torch.float32
    assert_allclose(sol32.u.double().numpy(), sol64.u.numpy(), atol=2e-3)
    assert_allclose(sol32.x.double().numpy(), sol64.x.numpy(), atol=2e-3)


def test_float32_gradients_close_to_float64() -> None:
    grads = []
    for dtype in (torch.float64, torch.float32):
        case = random_case(8, seed=14, dtype=dtype)
        leaves = [t.clone().requires_grad_() for t in (case.cost.O, case.cost.R1, case.params.C)]
        params = replace(case.params, C=leaves[2])
        sol = solve_case(
            replace(case, params=params, cost=CostParams(leaves[0], leaves[1], case.cost.R2))
        )
        loss = ((sol.x - case.target) ** 2).sum() + sol.u.sum()
        grads.append(torch.autograd.grad(loss, leaves))
    for g64, g32 in zip(*grads, strict=True):
        scale = float(g64.abs().max())
        assert_allclose(g32.double().numpy(), g64.numpy(), rtol=1e-2, atol=1e-3 * scale)


def test_disabled_backup_heater_and_zero_state_weight() -> None:
    case = random_case(4, seed=10)
    case.hi = case.hi.clone()
    case.hi[:, 1] = 0.0
    sol = solve_case(case)
    assert bool((sol.u[..., 1] == 0).all())
    # Without a state cost the plan is the projected minimiser of the control cost alone.
    cost: CostParams = case.cost
    u_lin = torch.randn(4, T, 2, generator=torch.Generator().manual_seed(1), dtype=DT)
    free = solve_case(
        replace(case, cost=CostParams(torch.zeros(4, dtype=DT), cost.R1, cost.R2)), u_lin=u_lin
    )
    R = torch.stack([cost.R1, cost.R2], 1)[:, None, :]
    expected = torch.minimum(torch.maximum(-u_lin / R, case.lo[:, None]), case.hi[:, None])
    assert_allclose(free.u.numpy(), expected.numpy(), atol=1e-12)


def test_mpc_plan_is_discretise_then_solve() -> None:
    case = random_case(3, seed=11)
    cop = ConstantCop(2.5)
    plan = solve_case(case, cop=cop, dt_h=0.5)
    dyn = discretise(case.params, case.t_out, case.q_sol, 0.5, cop)
    direct = solve_tracking_qp(dyn, case.x0, case.cost, case.target, case.lo, case.hi)
    assert_allclose(plan.u.numpy(), direct.u.numpy(), atol=1e-12)
    assert plan.converged and plan.iterations == direct.iterations


@pytest.mark.parametrize(
    ("change", "name"),
    [
        (lambda c: replace(c, x0=c.x0[:2]), "x0_c"),
        (lambda c: replace(c, target=c.target[:, :5]), "x_target_c"),
        (lambda c: replace(c, target=c.target * float("nan")), "x_target_c"),
        (lambda c: replace(c, hi=c.hi[:, :1]), "u_max_kw"),
        (lambda c: replace(c, lo=c.hi + 1), "u_min_kw"),
        (lambda c: replace(c, q_sol=c.q_sol[:, :3]), "q_sol_wm2"),
        (lambda c: replace(c, t_out=c.t_out * float("inf")), "t_out_c"),
        (lambda c: replace(c, cost=CostParams(c.cost.O, -c.cost.R1, c.cost.R2)), "R1"),
        (lambda c: replace(c, x0=c.x0.float()), "x0_c"),
    ],
)
def test_invalid_inputs_name_the_argument(change: Callable[[Case], Case], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        solve_case(change(random_case(3, seed=12)))


def test_invalid_warm_start_and_linear_term() -> None:
    case = random_case(2, seed=13)
    with pytest.raises(ValueError, match="u_init"):
        solve_case(case, u_init=torch.zeros(2, T, 3, dtype=DT))
    with pytest.raises(ValueError, match="u_lin"):
        solve_case(case, u_lin=torch.zeros(2, T, dtype=DT))
