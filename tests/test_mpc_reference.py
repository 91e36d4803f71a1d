"""bldgctl's MPC against the reference differentiable MPC, mpc.pytorch 0.0.6 (Amos et al.).

The reference puts x0 in the cost and its last control moves no state, so a 24-decision
plan is compared with its horizon T + 1 = 25: its stage 0 carries no state cost and its
last stage's control is inert (it only meets its own quadratic cost and bounds).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from torch import Tensor

from controller import CostParams, ParamBounds, ThermalParams, discretise, solve_tracking_qp

mpc_ref = pytest.importorskip("mpc.mpc")

pytestmark = pytest.mark.reference
# The reference calls torch.lu, whose deprecation warning torch raises from its own module
# (so pyproject's filter on module mpc.* misses it); only this message is ignored, only
# around the reference's calls.
TORCH_LU_DEPRECATED = r"torch\.lu is deprecated"
T = 24
DT = torch.float64


@dataclass
class Problems:
    state: Tensor  # (B, 6) θ_state
    cost: Tensor  # (B, 3) O, R1, R2
    x0: Tensor
    t_out: Tensor
    q_sol: Tensor
    target: Tensor
    lo: Tensor  # (B, T, 2)
    hi: Tensor
    u_lin: Tensor


def random_problems(B: int, seed: int) -> Problems:
    """Random feasible problems: θ_state inside the physical bounds, mixed bound activity."""
    g = torch.Generator().manual_seed(seed)

    def uniform(lo: float, hi: float, *shape: int) -> Tensor:
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=DT)

    low, high = ParamBounds().low_high(DT)
    frac = torch.rand(B, 6, generator=g, dtype=DT)
    state = low + (high - low) * frac
    state[:, :3] = torch.exp(low[:3].log() + (high[:3].log() - low[:3].log()) * frac[:, :3])
    cost = torch.exp(torch.stack([uniform(-1, 4, B), uniform(-4, 1, B), uniform(-4, 1, B)], 1))
    hi = torch.stack([uniform(0.5, 6, B), uniform(0.0, 8, B)], 1)[:, None, :].repeat(1, T, 1)
    lo = torch.zeros(B, T, 2, dtype=DT)
    # A quarter with bounds so wide that none is active, a quarter time-varying.
    wide = torch.arange(B) % 4 == 0
    lo[wide], hi[wide] = -1e3, 1e3
    varying = torch.arange(B) % 4 == 1
    hi[varying] *= uniform(0.3, 1.5, B, T, 2)[varying]
    lo[varying] = hi[varying] * uniform(0.0, 0.3, B, T, 2)[varying]
    u_lin = uniform(-0.5, 0.5, B, T, 2) * (torch.arange(B) % 3 == 0)[:, None, None]
    return Problems(
        state=state,
        cost=cost,
        x0=uniform(14, 24, B),
        t_out=uniform(-15, 15, B, 1) + uniform(-5, 5, B, T),
        q_sol=uniform(0, 600, B, T),
        target=uniform(18, 23, B, 1) + uniform(-1, 1, B, T),
        lo=lo,
        hi=hi,
        u_lin=u_lin,
    )


def reference_solve(
    A: Tensor,
    Bu: Tensor,
    f: Tensor,
    x0: Tensor,
    cost: Tensor,
    target: Tensor,
    lo: Tensor,
    hi: Tensor,
    u_lin: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """x (B,T), u (B,T,2) and the u of a second, longer run (to check convergence)."""
    B = A.shape[0]
    zero = torch.zeros(B, 1, dtype=DT)
    O_x = torch.cat([zero, cost[:, :1].expand(B, T)], 1)
    weights = torch.stack([O_x, cost[:, 1:2].expand(B, T + 1), cost[:, 2:3].expand(B, T + 1)], -1)
    C = torch.diag_embed(weights).transpose(0, 1)
    r = torch.cat([zero, target], 1)
    s = torch.cat([u_lin, torch.zeros(B, 1, 2, dtype=DT)], 1)
    c = torch.cat([(-O_x * r)[..., None], s], -1).transpose(0, 1)
    F = torch.cat([A[..., None], Bu], -1)[:, :, None, :].transpose(0, 1)
    u_lower = torch.cat([lo, lo[:, -1:]], 1).transpose(0, 1).contiguous()
    u_upper = torch.cat([hi, hi[:, -1:]], 1).transpose(0, 1).contiguous()
    outs = []
    for lqr_iter in (30, 40):
        controller = mpc_ref.MPC(
            1,
            2,
            T + 1,
            u_lower=u_lower,
            u_upper=u_upper,
            lqr_iter=lqr_iter,
            exit_unconverged=False,
            verbose=-1,
            n_batch=B,
        )
        x, u, _ = controller(x0[:, None], mpc_ref.QuadCost(C, c), mpc_ref.LinDx(F, f.T[..., None]))
        outs.append((x[1:, :, 0].T, u[:-1].transpose(0, 1)))
        if lqr_iter == 30:
            # Only the first run is differentiated; the second checks its convergence.
            C, c, F, f, x0 = (t.detach() for t in (C, c, F, f, x0))
    return outs[0][0], outs[0][1], outs[1][1]


NAMES = ("C", "R_m", "R_out", "T_m", "eta", "alpha", "O", "R1", "R2", "x0", "target")


def solve_both(p: Problems, which: str, weights: tuple[Tensor, Tensor]) -> dict[str, Tensor]:
    leaves = [t.clone().requires_grad_() for t in p.state.unbind(1)]
    leaves += [t.clone().requires_grad_() for t in p.cost.unbind(1)]
    leaves += [p.x0.clone().requires_grad_(), p.target.clone().requires_grad_()]
    params = ThermalParams(*leaves[:6])
    cost = torch.stack(leaves[6:9], 1)
    x0, target = leaves[9], leaves[10]
    dyn = discretise(params, p.t_out, p.q_sol)
    out: dict[str, Tensor] = {}
    if which == "ours":
        sol = solve_tracking_qp(
            dyn, x0, CostParams(*leaves[6:9]), target, p.lo, p.hi, u_lin=p.u_lin
        )
        x, u = sol.x, sol.u
    else:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", TORCH_LU_DEPRECATED, UserWarning)
            x, u, out["u_longer"] = reference_solve(
                dyn.A, dyn.Bu, dyn.f, x0, cost, target, p.lo, p.hi, p.u_lin
            )
    loss = (weights[0] * x).sum() + (weights[1] * u).sum() + 0.5 * (x**2).sum()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", TORCH_LU_DEPRECATED, UserWarning)
        grads = torch.autograd.grad(loss, leaves)
    out.update({"x": x.detach(), "u": u.detach()})
    out.update(dict(zip(NAMES, grads, strict=True)))
    return out


@pytest.fixture(scope="module")
def compared() -> tuple[Problems, dict[str, Tensor], dict[str, Tensor]]:
    B = 64
    problems = random_problems(B, seed=20240611)
    g = torch.Generator().manual_seed(7)
    weights = (
        torch.randn(B, T, generator=g, dtype=DT),
        torch.randn(B, T, 2, generator=g, dtype=DT),
    )
    ours = solve_both(problems, "ours", weights)
    reference = solve_both(problems, "reference", weights)
    return problems, ours, reference


def test_problem_set_covers_active_and_inactive_bounds(
    compared: tuple[Problems, dict[str, Tensor], dict[str, Tensor]],
) -> None:
    problems, ours, _ = compared
    u = ours["u"]
    at_bound = (u <= problems.lo) | (u >= problems.hi)
    per_problem = at_bound.any(dim=(1, 2))
    assert int(per_problem.sum()) >= 20
    assert int((~per_problem).sum()) >= 10
    assert int((~at_bound).any(dim=(1, 2)).sum()) >= 40


def test_reference_itself_converged(
    compared: tuple[Problems, dict[str, Tensor], dict[str, Tensor]],
) -> None:
    _, _, reference = compared
    assert_allclose(reference["u_longer"].numpy(), reference["u"].numpy(), atol=1e-8)


def test_plan_matches_reference(
    compared: tuple[Problems, dict[str, Tensor], dict[str, Tensor]],
) -> None:
    _, ours, reference = compared
    assert_allclose(ours["u"].numpy(), reference["u"].numpy(), atol=1e-5, rtol=0)
    assert_allclose(ours["x"].numpy(), reference["x"].numpy(), atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", NAMES)
def test_gradients_match_reference(
    compared: tuple[Problems, dict[str, Tensor], dict[str, Tensor]], name: str
) -> None:
    _, ours, reference = compared
    expected = reference[name].numpy()
    scale = np.abs(expected).max()
    assert scale > 0
    assert_allclose(ours[name].numpy(), expected, rtol=1e-3, atol=1e-7 * scale)
