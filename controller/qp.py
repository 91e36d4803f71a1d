r"""Batched box-constrained tracking QP for scalar-state LTV dynamics: the MPC's kernel.

For every building (first dimension B) it solves

.. math::

    \min_{u}\ \sum_{k=0}^{T-1} \tfrac12 O\,(X_k - r_k)^2
        + \tfrac12 u_k^\top \mathrm{diag}(R)\,u_k + s_k^\top u_k
    \quad \text{s.t.}\quad X_k = A_k X_{k-1} + b_k^\top u_k + f_k,\ X_{-1} = x_0,
    \quad l_k \le u_k \le h_k,

where :math:`X_k` is the temperature at the end of step k (``x[k+1]`` in Eq. 2), u_k has
two components (heat pump, backup heater), R > 0 and O ≥ 0: a strictly convex QP in the
2T controls. It is solved in the tracking error :math:`e_k = X_k - r_k`, whose drive is
:math:`f'_k = f_k + A_k r_{k-1} - r_k` (:math:`r_{-1} = x_0`).

Structure used. With the controls of a free set F unknown and the others fixed, the
stationarity conditions :math:`R_c u_{kc} + s_{kc} + b_{kc}\lambda_k = 0` (λ the costate)
and the dynamics reduce to one SPD *tridiagonal* system in μ = λ/O,

.. math::

    (L L^\top + O\,\mathrm{diag}\,\beta)\,\mu = c - \sigma,\qquad
    \beta_k = \sum_{c\in F} b_{kc}^2/R_c,\quad \sigma_k = \sum_{c\in F} b_{kc}s_{kc}/R_c,

with L the bidiagonal inverse of the dynamics (:math:`L_{k,k-1} = -A_k`) and c the drive
of the fixed controls plus f'. The free controls are
:math:`u_{kc} = -(s_{kc} + O b_{kc}\mu_k)/R_c`. A Newton step of the projected Newton
method (Bertsekas 1982) therefore costs O(T) per building.

Differentiation is implicit: the iterations run without autograd; with the final active
set fixed, the same reduced solve is replayed under autograd — the KKT conditions of that
active set — with the tridiagonal solve's own adjoint (:func:`controller.chain.tridiag_solve`).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from controller import chain as chain_module
from controller.chain import Chain, adjoint_recursion, tridiag_solve

# Armijo sufficient-decrease fraction and backtracking of the projected line search.
_ARMIJO = 1e-4
_BACKTRACK = 0.5
_MAX_BACKTRACKS = 30
# Drop converged buildings from the working set once this fraction of it has converged.
_SHRINK_FRACTION = 0.125
_SHRINK_MIN_BATCH = 64
# Tolerance floor as a multiple of machine epsilon: ~5.7e-14 in float64, ~3.1e-5 in float32.
_RESOLVABLE = 256.0
# Largest distance to a bound (kW) at which a control counts as ε-active.
_EPS_ACTIVE = 1e-3


class MpcConvergenceError(RuntimeError):
    """The QP iterations did not meet the tolerance within ``max_iter`` iterations.

    Attributes: ``iterations`` done, ``n_unconverged`` buildings, worst ``residual`` (kW).
    """

    def __init__(self, message: str, iterations: int, n_unconverged: int, residual: float):
        super().__init__(message)
        self.iterations = iterations
        self.n_unconverged = n_unconverged
        self.residual = residual


@dataclass(frozen=True)
class TrackingQp:
    """One tracking QP per building; all tensors share dtype and device.

    Attributes
    ----------
    A, f, r:
        (B, T) dynamics transition, affine drive (°C) and target (°C) of X_k.
    b, s, lo, hi:
        (B, T, 2) input gains (°C/kW), linear cost (1/kW) and bounds (kW).
    x0:
        (B,) initial temperature, °C.
    O:
        (B,) state weight (1/°C²).
    R:
        (B, 2) control weights (1/kW²).
    """

    A: Tensor
    b: Tensor
    f: Tensor
    x0: Tensor
    O: Tensor  # noqa: E741 (the paper's name)
    R: Tensor
    r: Tensor
    s: Tensor
    lo: Tensor
    hi: Tensor


@dataclass(frozen=True)
class QpResult:
    """Solution u (B, T, 2), states X (B, T) and the number of iterations taken."""

    u: Tensor
    x: Tensor
    iterations: int


@dataclass(frozen=True)
class _Centred:
    """The QP in the tracking error, with the per-building constants the solves reuse."""

    A: Tensor
    b: Tensor
    f: Tensor  # drive f' of the error, (B, T)
    O: Tensor  # noqa: E741
    R: Tensor  # (B, 1, 2)
    s: Tensor
    lo: Tensor
    hi: Tensor
    b_over_r: Tensor  # (B, T, 2)
    base_diag: Tensor  # (B, T) diagonal of L Lᵀ
    off: Tensor  # (B, T-1) off-diagonal of L Lᵀ

    @classmethod
    def of(cls, p: TrackingQp) -> _Centred:
        previous = torch.cat([p.x0[:, None], p.r[:, :-1]], dim=1)
        a_next = p.A[:, 1:]
        R = p.R[:, None, :]
        return cls(
            A=p.A,
            b=p.b,
            f=p.f + p.A * previous - p.r,
            O=p.O,
            R=R,
            s=p.s,
            lo=p.lo,
            hi=p.hi,
            b_over_r=p.b / R,
            base_diag=torch.cat([torch.ones_like(p.A[:, :1]), 1.0 + a_next * a_next], dim=1),
            off=-a_next,
        )

    def select(self, idx: Tensor) -> _Centred:
        return _Centred(*(getattr(self, f.name).index_select(0, idx) for f in fields(self)))

    def detach(self) -> _Centred:
        return _Centred(*(getattr(self, f.name).detach() for f in fields(self)))


def _dot2(a: Tensor, b: Tensor) -> Tensor:
    """Σ_c a[..., c]·b[..., c] over the two controls (cheaper than a size-2 reduction)."""
    return torch.addcmul(a[..., 0] * b[..., 0], a[..., 1], b[..., 1])


def _clip(u: Tensor, q: _Centred) -> Tensor:
    return torch.clamp(u, min=q.lo, max=q.hi)


def _reduced_solve(
    q: _Centred,
    free: Tensor,
    u_fixed: Tensor | None,
    s: Tensor,
    drive: Tensor | None,
    dense: bool,
) -> tuple[Tensor, Tensor]:
    """Minimiser u over the free controls (B,T,2 bool), the others held at ``u_fixed``,
    and μ (B, T), with which the tracking error is e = Lᵀμ (and λ = O·μ).

    ``s`` is the linear cost and ``drive`` the affine error drive; None means zero for
    ``u_fixed`` and ``drive``.
    """
    b_over_r = torch.where(free, q.b_over_r, 0.0)
    beta = _dot2(b_over_r, q.b)
    rhs = -_dot2(b_over_r, s)
    if u_fixed is not None:
        fixed = torch.where(free, 0.0, u_fixed)
        rhs = rhs + _dot2(q.b, fixed)
    if drive is not None:
        rhs = rhs + drive
    mu = tridiag_solve(torch.addcmul(q.base_diag, q.O[:, None], beta), q.off, rhs, dense)
    u_free = -torch.addcmul(s, q.b, (q.O[:, None] * mu)[:, :, None]) / q.R
    if u_fixed is None:
        return torch.where(free, u_free, 0.0), mu
    return torch.where(free, u_free, fixed), mu


def _error_from_mu(q: _Centred, mu: Tensor) -> Tensor:
    """(B, T) e = Lᵀμ: e_k = μ_k − A_{k+1} μ_{k+1} (the last without a successor)."""
    return mu - torch.cat([q.A[:, 1:] * mu[:, 1:], torch.zeros_like(mu[:, :1])], dim=1)


def _gradient(q: _Centred, chain: Chain, u: Tensor) -> Tensor:
    """(B,T,2) gradient R u + s + b λ of the objective at u (λ the costate)."""
    err = chain.propagate(_dot2(q.b, u) + q.f)
    lam = q.O[:, None] * chain.adjoint(err)
    return torch.addcmul(torch.addcmul(q.s, q.R, u), q.b, lam[:, :, None])


def _decrease(q: _Centred, chain: Chain, grad: Tensor, step: Tensor) -> Tensor:
    """(B,) J(u) − J(u + Δ) = −gᵀΔ − ½ΔᵀHΔ, free of the cancellation in J(u) − J(u + Δ)."""
    dx = chain.propagate(_dot2(q.b, step))
    quad = q.O * (dx * dx).sum(1) + (q.R * step * step).sum((1, 2))
    return -(grad * step).sum((1, 2)) - 0.5 * quad


def _hessian_diagonal(q: _Centred, chain: Chain) -> Tensor:
    """(B,T,2) diagonal of the condensed Hessian: R_c + O b_kc² Σ_{j≥k} M[j,k]²."""
    if chain.M is not None:
        col_sq = (chain.M * chain.M).sum(1)
    else:
        col_sq = adjoint_recursion(q.A * q.A, torch.ones_like(q.A))
    return torch.addcmul(q.R, q.O[:, None, None] * q.b * q.b, col_sq[:, :, None])


def _natural_residual(u: Tensor, grad: Tensor, h_diag: Tensor, q: _Centred) -> Tensor:
    """(B,) max |u − Π(u − g/diag H)| in kW; zero exactly at the KKT point."""
    return (u - _clip(u - grad / h_diag, q)).abs().amax(dim=(1, 2))


def effective_tolerance(tol: float, lo: Tensor, hi: Tensor) -> Tensor:
    """(B,) residual tolerance in kW: ``tol`` floored at what the dtype can resolve,
    scaled by 1 + the largest bound magnitude."""
    scale = 1.0 + torch.maximum(lo.abs(), hi.abs()).amax(dim=(1, 2))
    return max(tol, _RESOLVABLE * torch.finfo(lo.dtype).eps) * scale


def _iterate(q: _Centred, u_init: Tensor | None, tol: float, max_iter: int) -> tuple[Tensor, int]:
    """Projected Newton on the box QP; returns the converged u and the iteration count."""
    B = q.A.shape[0]
    dense = B <= chain_module.DENSE_MAX_BATCH
    if u_init is None:
        all_free = torch.ones_like(q.b, dtype=torch.bool)
        u_init = _reduced_solve(q, all_free, None, q.s, q.f, dense)[0]
    u_all = _clip(u_init, q)
    tol_w = effective_tolerance(tol, q.lo, q.hi)
    work = torch.arange(B, device=q.A.device)
    sub, u = q, u_all
    chain = Chain(sub.A, dense)
    h_diag = _hessian_diagonal(sub, chain)
    iterations = 0
    while True:
        grad = _gradient(sub, chain, u)
        res = _natural_residual(u, grad, h_diag, sub)
        done = res <= tol_w
        n_done = int(done.sum())
        if n_done == len(work):
            return u_all.index_copy(0, work, u), iterations
        finite = torch.isfinite(res)
        if not bool(finite.all()):
            raise MpcConvergenceError(
                f"MPC QP: non-finite iterates for {int((~finite).sum())} of {B} building(s) "
                "(dynamics or costs so extreme that the horizon overflows)",
                iterations=iterations,
                n_unconverged=len(work) - n_done,
                residual=float("inf"),
            )
        if iterations >= max_iter:
            worst = float(res[~done].max())
            raise MpcConvergenceError(
                f"MPC QP did not converge in {iterations} iteration(s): "
                f"{len(work) - n_done} of {B} building(s) above tolerance "
                f"(worst scaled residual {worst:.3g} kW)",
                iterations=iterations,
                n_unconverged=len(work) - n_done,
                residual=worst,
            )
        if len(work) >= _SHRINK_MIN_BATCH and n_done >= _SHRINK_FRACTION * len(work):
            u_all = u_all.index_copy(0, work, u)
            keep = (~done).nonzero()[:, 0]
            work = work.index_select(0, keep)
            sub = sub.select(keep)
            dense = len(work) <= chain_module.DENSE_MAX_BATCH
            chain = Chain(sub.A, dense)
            h_diag, tol_w, u, grad, res = (
                t.index_select(0, keep) for t in (h_diag, tol_w, u, grad, res)
            )
            done = torch.zeros_like(res, dtype=torch.bool)
            n_done = 0
        iterations += 1

        # Bertsekas' ε-active set: near a bound with the gradient pushing outwards. Those
        # controls take a diagonally scaled projected-gradient step, the rest a Newton step.
        eps = res.clamp(max=_EPS_ACTIVE)[:, None, None]
        clamped = ((u <= sub.lo + eps) & (grad > 0)) | ((u >= sub.hi - eps) & (grad < 0))
        # The Newton step solves the QP in the step itself (linear term g, no drive), so the
        # solve's rounding shrinks with g: iterative refinement for free.
        newton = _reduced_solve(sub, ~clamped, None, grad, None, dense)[0]
        diag_step = _clip(u - grad / h_diag, sub) - u
        direction = torch.where(clamped, diag_step, newton)
        if n_done:
            direction = torch.where(done[:, None, None], 0.0, direction)

        alpha = torch.ones_like(res)
        pending = ~done
        u_next = u
        for _ in range(_MAX_BACKTRACKS):
            # The trial point itself (not u + step) so a clipped control sits exactly on its bound.
            trial = _clip(torch.addcmul(u, alpha[:, None, None], direction), sub)
            step = trial - u
            predicted = -(grad * step).sum((1, 2))
            ok = pending & (_decrease(sub, chain, grad, step) >= _ARMIJO * predicted)
            u_next = torch.where(ok[:, None, None], trial, u_next)
            pending = pending & ~ok
            if not bool(pending.any()):
                break
            alpha = torch.where(pending, alpha * _BACKTRACK, alpha)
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
    q = _Centred.of(p)
    with torch.no_grad():
        start = None if u_init is None else u_init.detach()
        u_star, iterations = _iterate(q.detach(), start, tol, max_iter)
    dense = p.A.shape[0] <= chain_module.DENSE_MAX_BATCH
    with torch.no_grad():
        x_star = Chain(p.A, dense).propagate(_dot2(p.b, u_star) + q.f) + p.r
    differentiable = torch.is_grad_enabled() and any(
        getattr(p, f.name).requires_grad for f in fields(p)
    )
    if not differentiable:
        return QpResult(u=u_star, x=x_star, iterations=iterations)
    at_lo = u_star <= p.lo.detach()
    at_hi = u_star >= p.hi.detach()
    u_bound = torch.where(at_lo, p.lo, p.hi)
    u_replay, mu = _reduced_solve(q, ~(at_lo | at_hi), u_bound, q.s, q.f, dense)
    x_replay = p.r + _error_from_mu(q, mu)
    # The values are the refined iterate and its rollout (the one-shot replay is less
    # accurate in float32); the derivatives are the replay's, i.e. those of the KKT system
    # of the final active set.
    u = u_star + (u_replay - u_replay.detach())
    x = x_star + (x_replay - x_replay.detach())
    return QpResult(u=u, x=x, iterations=iterations)
