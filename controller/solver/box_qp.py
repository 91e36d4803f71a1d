r"""Batched box-constrained tracking QP for scalar-state LTV dynamics: the MPC's kernel.

Derivations and details: docs/solver.md, "The box QP".
"""

from __future__ import annotations

from dataclasses import fields

import torch
from torch import Tensor

from controller.solver import box_qp_numpy as small_qp
from controller.solver import thresholds
from controller.solver.convergence import (
    ARMIJO,
    BACKTRACK,
    EPS_ACTIVE,
    MAX_BACKTRACKS,
    RESOLVABLE,
    MpcConvergenceError,
    non_finite,
    not_converged,
)
from controller.solver.newton import Backend, Centred, backend_for, dot2
from controller.solver.problem import QpResult, TrackingQp
from controller.solver.sensitivity import kkt_replay
from controller.solver.state_chain import Chain
from controller.solver.threads import single_thread_if_small

__all__ = ["MpcConvergenceError", "QpResult", "TrackingQp", "effective_tolerance", "solve_box_qp"]

# Drop converged buildings from the working set once this fraction of it has converged.
_SHRINK_FRACTION = 0.125


def _natural_residual(u: Tensor, grad: Tensor, h_diag: Tensor, q: Centred) -> Tensor:
    """(B,) max |u − Π(u − g/diag H)| in kW; zero exactly at the KKT point."""
    return (u - q.clip(u - grad / h_diag)).abs().amax(dim=(1, 2))


def effective_tolerance(tol: float, lo: Tensor, hi: Tensor) -> Tensor:
    """(B,) residual tolerance in kW: ``tol`` floored at what the dtype can resolve,
    scaled by 1 + the largest bound magnitude."""
    scale = 1.0 + torch.maximum(lo.abs(), hi.abs()).amax(dim=(1, 2))
    return max(tol, RESOLVABLE * torch.finfo(lo.dtype).eps) * scale


def _iterate(
    backend: Backend, u_init: Tensor | None, tol: float, max_iter: int
) -> tuple[Tensor, int]:
    """Projected Newton on the box QP; returns the converged u and the iteration count."""
    q = backend.q
    B = q.A.shape[0]
    u_all = q.clip(backend.unconstrained() if u_init is None else u_init)
    tol_w = effective_tolerance(tol, q.lo, q.hi)
    work = torch.arange(B, device=q.A.device)
    u = u_all
    h_diag = backend.hessian_diagonal()
    iterations = 0
    while True:
        sub = backend.q
        grad = backend.gradient(u)
        res = _natural_residual(u, grad, h_diag, sub)
        done = res <= tol_w
        n_done = int(done.sum())
        if n_done == len(work):
            return (u if len(work) == B else u_all.index_copy(0, work, u)), iterations
        finite = torch.isfinite(res)
        if not bool(finite.all()):
            raise non_finite(iterations, len(work) - n_done, int((~finite).sum()), B)
        if iterations >= max_iter:
            raise not_converged(iterations, len(work) - n_done, B, float(res[~done].max()))
        if len(work) >= thresholds.SHRINK_MIN_BATCH and n_done >= _SHRINK_FRACTION * len(work):
            u_all = u_all.index_copy(0, work, u)
            keep = (~done).nonzero()[:, 0]
            work = work.index_select(0, keep)
            backend = backend.select(keep)
            sub = backend.q
            h_diag, tol_w, u, grad, res = (
                t.index_select(0, keep) for t in (h_diag, tol_w, u, grad, res)
            )
            done = torch.zeros_like(res, dtype=torch.bool)
            n_done = 0
        iterations += 1

        # Bertsekas' ε-active set: near a bound with the gradient pushing outwards. Those
        # controls take a diagonally scaled projected-gradient step, the rest a Newton step.
        eps = res.clamp(max=EPS_ACTIVE)[:, None, None]
        clamped = ((u <= sub.lo + eps) & (grad > 0)) | ((u >= sub.hi - eps) & (grad < 0))
        newton = backend.newton(~clamped, grad)
        diag_step = sub.clip(u - grad / h_diag) - u
        direction = torch.where(clamped, diag_step, newton)
        if n_done:
            direction = torch.where(done[:, None, None], 0.0, direction)

        alpha = torch.ones_like(res)
        pending = ~done
        u_next = u
        for _ in range(MAX_BACKTRACKS):
            # The trial point itself (not u + step) so a clipped control sits exactly on
            # its bound.
            trial = sub.clip(torch.addcmul(u, alpha[:, None, None], direction))
            decrease, predicted = backend.decrease(grad, trial - u)
            ok = pending & (decrease >= ARMIJO * predicted)
            u_next = torch.where(ok[:, None, None], trial, u_next)
            pending = pending & ~ok
            if not bool(pending.any()):
                break
            alpha = torch.where(pending, alpha * BACKTRACK, alpha)
        u = u_next


def solve_box_qp(
    p: TrackingQp,
    *,
    u_init: Tensor | None = None,
    tol: float = 1e-9,
    max_iter: int = 100,
) -> QpResult:
    """Exact minimiser of the batched QP, differentiable by implicit differentiation.

    Parameters
    ----------
    p:
        The problems; any of its tensors may require gradients.
    u_init:
        (B, T, 2) warm start (projected onto the box); the all-free minimiser, projected,
        when omitted.
    tol:
        Tolerance in kW on the scaled natural residual max|u − Π(u − g/diag H)|, scaled by
        1 + max|bound| and floored at what the dtype resolves.
    max_iter:
        Maximum projected Newton iterations.

    Raises
    ------
    MpcConvergenceError
        When some building is above tolerance after ``max_iter`` iterations.
    """
    with single_thread_if_small(p.A.shape[0]):
        return _solve(p, u_init, tol, max_iter)


def _solve(p: TrackingQp, u_init: Tensor | None, tol: float, max_iter: int) -> QpResult:
    start = None if u_init is None else u_init.detach()
    if small_qp.applies(p.A):
        u_star, e_star, mu_star, iterations = small_qp.solve(p, start, tol, max_iter)
    else:
        with torch.no_grad():
            q = _centred(p)
            chain = Chain(q.A, p.A.shape[0] <= thresholds.DENSE_CHAIN_MAX_BATCH)
            u_star, iterations = _iterate(backend_for(q, chain), start, tol, max_iter)
            e_star = chain.propagate(dot2(q.b, u_star) + q.f)
            mu_star = chain.adjoint(e_star)
    differentiable = torch.is_grad_enabled() and any(
        getattr(p, f.name).requires_grad for f in fields(p)
    )
    if not differentiable:
        return QpResult(u=u_star, x=e_star + p.r, iterations=iterations)
    at_lo = u_star <= p.lo.detach()
    at_hi = u_star >= p.hi.detach()
    # Values: the refined iterate and its rollout (a one-shot solve is less accurate in
    # float32); derivatives: those of the KKT system of the final active set.
    u, x = kkt_replay(
        p.A,
        p.b,
        p.f,
        p.x0,
        p.O,
        p.R,
        p.r,
        p.s,
        p.lo,
        p.hi,
        at_lo,
        ~(at_lo | at_hi),
        p.A.shape[0] <= thresholds.DENSE_CHAIN_MAX_BATCH,
        u_star,
        e_star,
        mu_star,
    )
    return QpResult(u=u, x=x, iterations=iterations)


def _error_drive(p: TrackingQp) -> Tensor:
    """f'_k = f_k + A_k r_{k-1} − r_k (r_{-1} = x0), the drive of e_k = X_k − r_k."""
    previous = torch.cat([p.x0[:, None], p.r[:, :-1]], dim=1)
    return p.f + p.A * previous - p.r


def _centred(p: TrackingQp) -> Centred:
    return Centred.build(p.A, p.b, _error_drive(p), p.O, p.R[:, None, :], p.s, p.lo, p.hi)
