"""The NumPy path for a handful of buildings (controller.solver.box_qp_numpy,
controller.solver.sensitivity_numpy): taken for B ≤ 16 on the CPU, and the same plans, iterations,
gradients and errors as the torch back-ends (Condensed and Structured)."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import pytest
import torch
from numpy.testing import assert_allclose

from controller import (
    CostParams,
    LinearDynamics,
    MpcConvergenceError,
    discretise,
    solve_tracking_qp,
)
from controller.solver import box_qp_numpy as small_qp
from controller.solver import sensitivity_numpy as small_kkt
from controller.solver import thresholds
from controller.solver.thresholds import SMALL_BATCH
from tests.helpers.mpc import T, random_case, solve_case


def _spy(monkeypatch: pytest.MonkeyPatch) -> dict[str, int]:
    calls = {"solve": 0, "backward": 0}

    def counted(module: Any, name: str) -> None:
        original = getattr(module, name)

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            calls[name] += 1
            return original(*args, **kwargs)

        monkeypatch.setattr(module, name, wrapper)

    counted(small_qp, "solve")
    counted(small_kkt, "backward")
    return calls


def _solve_with_grads(B: int, seed: int, dtype: torch.dtype, **kwargs: Any) -> tuple[Any, ...]:
    """x, u, iterations and the gradients of a loss w.r.t. θ_cost, C, x0, targets, bounds."""
    case = random_case(B, seed=seed, dtype=dtype)
    case.hi = case.hi[:, None, :].repeat(1, T, 1)
    cost: CostParams = case.cost
    leaves = [
        t.clone().requires_grad_()
        for t in (cost.O, cost.R1, cost.R2, case.params.C, case.x0, case.target, case.hi)
    ]
    o_w, R1, R2, C, x0, target, hi = leaves
    params = replace(case.params, C=C)
    sol = solve_case(
        replace(case, params=params, cost=CostParams(o_w, R1, R2), x0=x0, target=target, hi=hi),
        **kwargs,
    )
    loss = ((sol.x - 21.0) ** 2).sum() + (sol.u * torch.arange(1.0, 3.0, dtype=dtype)).sum()
    grads = torch.autograd.grad(loss, leaves)
    return (sol.x.detach(), sol.u.detach(), sol.iterations, *grads)


@pytest.mark.parametrize("B", [1, SMALL_BATCH])
def test_numpy_path_taken_for_small_batches(B: int, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _spy(monkeypatch)
    _solve_with_grads(B, seed=1, dtype=torch.float64)
    assert calls == {"solve": 1, "backward": 1}


def test_larger_batches_keep_the_torch_path(monkeypatch: pytest.MonkeyPatch) -> None:
    calls = _spy(monkeypatch)
    _solve_with_grads(SMALL_BATCH + 1, seed=1, dtype=torch.float64)
    assert calls == {"solve": 0, "backward": 0}


@pytest.mark.parametrize(
    ("dtype", "tol"), [(torch.float64, 1e-9), (torch.float32, 2e-3)], ids=["f64", "f32"]
)
@pytest.mark.parametrize("B", [1, 5, SMALL_BATCH])
def test_same_results_as_the_torch_back_ends(
    B: int, dtype: torch.dtype, tol: float, monkeypatch: pytest.MonkeyPatch
) -> None:
    results = []
    for seed in (2, 3):
        numpy_path = _solve_with_grads(B, seed, dtype)
        monkeypatch.setattr(thresholds, "NUMPY_MAX_BATCH", 0)
        condensed = _solve_with_grads(B, seed, dtype)
        monkeypatch.setattr(thresholds, "SMALL_BATCH", 0)
        structured = _solve_with_grads(B, seed, dtype)
        monkeypatch.undo()
        results.append((numpy_path, condensed, structured))
    for numpy_path, condensed, structured in results:
        assert numpy_path[1].dtype == dtype
        assert numpy_path[2] == condensed[2] == structured[2]  # iterations
        values = zip(*(r[:2] + r[3:] for r in (numpy_path, condensed, structured)), strict=True)
        for a, b, c in values:
            assert a.dtype == b.dtype == c.dtype == dtype
            # float32 implicit gradients of a building near an active-set change differ
            # between the torch back-ends themselves: allow that spread on top of tol.
            spread = (b - c).abs().numpy() if dtype == torch.float32 else 0.0
            scale = max(1.0, float(b.abs().max()))
            for other in (b, c):
                bound = tol * scale + tol * other.abs().numpy() + spread
                assert ((a - other).abs().numpy() <= bound).all()


def test_warm_start_matches_the_torch_path(monkeypatch: pytest.MonkeyPatch) -> None:
    case = random_case(4, seed=4)
    cold = solve_case(case)
    u_init = cold.u + 0.05 * torch.rand(cold.u.shape, dtype=cold.u.dtype)
    warm = solve_case(case, u_init=u_init)
    monkeypatch.setattr(thresholds, "NUMPY_MAX_BATCH", 0)
    warm_torch = solve_case(case, u_init=u_init)
    assert warm.iterations == warm_torch.iterations
    assert_allclose(warm.u.numpy(), warm_torch.u.numpy(), atol=1e-10)
    assert_allclose(warm.u.numpy(), cold.u.numpy(), atol=1e-9)
    assert solve_case(case, u_init=cold.u).iterations == 0


def test_too_few_iterations_raise_the_same_typed_error(monkeypatch: pytest.MonkeyPatch) -> None:
    case = random_case(SMALL_BATCH, seed=7)
    needed = solve_case(case).iterations
    assert needed >= 2
    errors = []
    for max_batch in (SMALL_BATCH, 0):
        monkeypatch.setattr(thresholds, "NUMPY_MAX_BATCH", max_batch)
        with pytest.raises(MpcConvergenceError) as info:
            solve_case(case, max_iter=needed - 1)
        errors.append(info.value)
    numpy_error, torch_error = errors
    assert numpy_error.iterations == torch_error.iterations == needed - 1
    assert numpy_error.n_unconverged == torch_error.n_unconverged >= 1
    assert_allclose(numpy_error.residual, torch_error.residual, rtol=1e-6)
    assert str(numpy_error).split("(")[0] == str(torch_error).split("(")[0]


@pytest.mark.parametrize("max_batch", [SMALL_BATCH, 0], ids=["numpy", "torch"])
def test_overflowing_horizon_raises_the_typed_error(
    max_batch: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Dynamics so unstable that the horizon overflows float64: a typed error, not NaNs."""
    monkeypatch.setattr(thresholds, "NUMPY_MAX_BATCH", max_batch)
    case = random_case(2, seed=8)
    dyn = discretise(case.params, case.t_out, case.q_sol)
    dyn = LinearDynamics(torch.full_like(dyn.A, 1e20), dyn.Bu, dyn.f)
    with pytest.raises(MpcConvergenceError, match="non-finite") as info:
        solve_tracking_qp(dyn, case.x0, case.cost, case.target, case.lo, case.hi)
    assert info.value.residual == float("inf")
