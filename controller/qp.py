r"""Batched box-constrained tracking QP for scalar-state LTV dynamics: the MPC's kernel.

For every building (first dimension B) it solves

.. math::

    \min_{u}\ \sum_{k=0}^{T-1} \tfrac12 O\,(X_k - r_k)^2
        + \tfrac12 u_k^\top \mathrm{diag}(R)\,u_k + s_k^\top u_k
    \quad \text{s.t.}\quad X_k = A_k X_{k-1} + b_k^\top u_k + f_k,\ X_{-1} = x_0,
    \quad l_k \le u_k \le h_k,

where :math:`X_k` is the temperature at the end of step k (``x[k+1]`` in Eq. 2), u_k has
two components (heat pump, backup heater) and R > 0, O ≥ 0. It is a strictly convex QP
in the 2T controls.

Structure used. With the free controls of an active set F and the others fixed, the
stationarity conditions :math:`R_c u_{kc} + s_{kc} + b_{kc}\lambda_k = 0` (λ the costate)
and the dynamics reduce to one symmetric positive-definite *tridiagonal* system in
μ = λ/O,

.. math::

    (L L^\top + O\,\mathrm{diag}\,\beta)\,\mu = c - \sigma - L r,\qquad
    \beta_k = \sum_{c\in F} b_{kc}^2/R_c,\quad \sigma_k = \sum_{c\in F} b_{kc}s_{kc}/R_c,

with L the unit lower-bidiagonal matrix of the dynamics (:math:`L_{k,k-1} = -A_k`) and c
the drive of the fixed controls, f and :math:`A_0x_0`. The free controls are then
:math:`u_{kc} = -(s_{kc} + O b_{kc}\mu_k)/R_c` and :math:`X = r + L^\top\mu`. Each Newton
step of the projected Newton method (Bertsekas 1982) therefore costs O(T) per building.

Differentiation is implicit: iterations run without autograd; with the final active set
fixed, the same reduced solve is replayed under autograd (the KKT conditions of that
active set), the tridiagonal solve having its own adjoint (:class:`_TridiagSolve`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

# Below this batch size one dense batched LAPACK call beats T small vector operations.
_DENSE_MAX_BATCH = 256
# Armijo sufficient-decrease fraction and backtracking factor of the projected line search.
_ARMIJO = 1e-4
_BACKTRACK = 0.5
_MAX_BACKTRACKS = 30
# Shrink the working set once this fraction of it has converged (large batches only).
_SHRINK_FRACTION = 0.125
_SHRINK_MIN_BATCH = 64
# Tolerance floor as a multiple of machine epsilon: ~5.7e-14 in float64, ~3.1e-5 in float32.
_RESOLVABLE = 256.0
# Largest distance to a bound (kW) at which a control counts as ε-active.
_EPS_ACTIVE = 1e-3


class MpcConvergenceError(RuntimeError):
    """The QP iterations did not meet the tolerance within ``max_iter`` iterations."""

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

    def select(self, idx: Tensor) -> TrackingQp:
        """The sub-problem of the buildings ``idx``."""
        return TrackingQp(*(getattr(self, n).index_select(0, idx) for n in _FIELDS))

    def detach(self) -> TrackingQp:
        return TrackingQp(*(getattr(self, n).detach() for n in _FIELDS))


_FIELDS = ("A", "b", "f", "x0", "O", "R", "r", "s", "lo", "hi")


@dataclass(frozen=True)
class QpResult:
    """Solution u (B, T, 2), states X (B, T) and the number of iterations taken."""

    u: Tensor
    x: Tensor
    iterations: int


# ---------------------------------------------------------------------------------------
# Scalar recursions, dense (small batches) or as a loop over the horizon (large ones).


def _transition_matrix(A: Tensor) -> Tensor:
    """(B, T, T) lower-triangular M with M[k, j] = Π_{i=j+1..k} A_i (so X = M·drive)."""
    T = A.shape[1]
    strict = torch.ones(T, T, dtype=torch.bool, device=A.device).tril(-1)
    W = torch.where(strict, A[:, :, None], torch.ones_like(A)[:, :, None])
    return torch.cumprod(W, dim=1).tril()


class _Chain:
    """X_k = A_k X_{k-1} + w_k and its adjoint, for one batch of dynamics."""

    def __init__(self, A: Tensor, dense: bool) -> None:
        self.A = A
        self.M = _transition_matrix(A) if dense else None

    def propagate(self, w: Tensor, x0: Tensor) -> Tensor:
        """(B, T) states X under the drive w (B, T) from x0 (B,)."""
        w = torch.cat([w[:, :1] + self.A[:, :1] * x0[:, None], w[:, 1:]], dim=1)
        if self.M is not None:
            return (self.M @ w[:, :, None])[:, :, 0]
        xs = []
        x = w[:, 0]
        xs.append(x)
        for k in range(1, w.shape[1]):
            x = torch.addcmul(w[:, k], self.A[:, k], x)
            xs.append(x)
        return torch.stack(xs, dim=1)

    def adjoint(self, w: Tensor, A: Tensor | None = None) -> Tensor:
        """(B, T) λ = Mᵀw: λ_{T-1} = w_{T-1}, λ_k = w_k + A_{k+1} λ_{k+1}."""
        if A is None and self.M is not None:
            return (self.M.mT @ w[:, :, None])[:, :, 0]
        A = self.A if A is None else A
        T = w.shape[1]
        lam = w[:, T - 1]
        out = [lam]
        for k in range(T - 2, -1, -1):
            lam = torch.addcmul(w[:, k], A[:, k + 1], lam)
            out.append(lam)
        out.reverse()
        return torch.stack(out, dim=1)


# ---------------------------------------------------------------------------------------
# Symmetric positive-definite tridiagonal solve with its adjoint.


def _tridiag_factor(diag: Tensor, off: Tensor, dense: bool) -> tuple[Tensor, ...]:
    """Cholesky factor of the tridiagonal K (diag (B,T), off (B,T-1) above/below)."""
    if dense:
        K = torch.diag_embed(diag) + torch.diag_embed(off, 1) + torch.diag_embed(off, -1)
        L, info = torch.linalg.cholesky_ex(K)
        return (L, info)
    # K = L Lᵀ with L lower bidiagonal: l_k on the diagonal, e_k below it.
    inv_l = []
    e = []
    lk = torch.sqrt(diag[:, 0])
    inv_l.append(1.0 / lk)
    for k in range(off.shape[1]):
        ek = off[:, k] * inv_l[-1]
        lk = torch.sqrt(torch.addcmul(diag[:, k + 1], ek, ek, value=-1.0))
        e.append(ek)
        inv_l.append(1.0 / lk)
    return (torch.stack(inv_l, dim=1), torch.stack(e, dim=1) if e else off)


def _tridiag_factor_ok(factor: tuple[Tensor, ...], dense: bool) -> Tensor:
    """(B,) bool: the factorisation succeeded (K numerically positive definite)."""
    if dense:
        return factor[1] == 0
    return torch.isfinite(factor[0]).all(dim=1)


def _tridiag_apply_inverse(factor: tuple[Tensor, ...], rhs: Tensor, dense: bool) -> Tensor:
    if dense:
        return torch.cholesky_solve(rhs[:, :, None], factor[0])[:, :, 0]
    inv_l, e = factor
    T = rhs.shape[1]
    z = rhs[:, 0] * inv_l[:, 0]
    zs = [z]
    for k in range(1, T):
        z = torch.addcmul(rhs[:, k], e[:, k - 1], z, value=-1.0) * inv_l[:, k]
        zs.append(z)
    mu = zs[-1] * inv_l[:, -1]
    mus = [mu]
    for k in range(T - 2, -1, -1):
        mu = torch.addcmul(zs[k], e[:, k], mu, value=-1.0) * inv_l[:, k]
        mus.append(mu)
    mus.reverse()
    return torch.stack(mus, dim=1)


class _TridiagSolve(torch.autograd.Function):
    """μ = K⁻¹y for the SPD tridiagonal K(diag, off), with the adjoint K⁻¹ reused."""

    @staticmethod
    def forward(ctx: Any, diag: Tensor, off: Tensor, rhs: Tensor, dense: bool) -> Tensor:
        factor = _tridiag_factor(diag, off, dense)
        mu = _tridiag_apply_inverse(factor, rhs, dense)
        ctx.dense = dense
        ctx.save_for_backward(mu, *factor)
        return mu

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, grad_mu: Tensor) -> tuple[Tensor | None, ...]:
        mu, *factor = ctx.saved_tensors
        y_bar = _tridiag_apply_inverse(tuple(factor), grad_mu, ctx.dense)
        grad_diag = -y_bar * mu
        grad_off = -(y_bar[:, 1:] * mu[:, :-1] + y_bar[:, :-1] * mu[:, 1:])
        return grad_diag, grad_off, y_bar, None


def _tridiag_solve(diag: Tensor, off: Tensor, rhs: Tensor, dense: bool) -> Tensor:
    out: Tensor = _TridiagSolve.apply(diag, off, rhs, dense)
    return out


# ---------------------------------------------------------------------------------------
# The reduced (active-set) solve, objective and gradient.


def _reduced_solve(p: TrackingQp, free: Tensor, u_fixed: Tensor, dense: bool) -> Tensor:
    """Minimiser over the free controls (B,T,2 bool) with the others held at ``u_fixed``."""
    m = free.to(p.b.dtype)
    gain_over_r = m * p.b / p.R[:, None, :]
    beta = (gain_over_r * p.b).sum(-1)
    sigma = (gain_over_r * p.s).sum(-1)
    drive_fixed = ((1.0 - m) * p.b * u_fixed).sum(-1)
    c = drive_fixed + p.f
    c = torch.cat([c[:, :1] + p.A[:, :1] * p.x0[:, None], c[:, 1:]], dim=1)
    L_r = torch.cat([p.r[:, :1], p.r[:, 1:] - p.A[:, 1:] * p.r[:, :-1]], dim=1)
    a_sq = torch.cat([torch.zeros_like(p.A[:, :1]), p.A[:, 1:] ** 2], dim=1)
    diag = 1.0 + a_sq + p.O[:, None] * beta
    mu = _tridiag_solve(diag, -p.A[:, 1:], c - sigma - L_r, dense)
    u_free = -(p.s + p.b * (p.O[:, None] * mu)[:, :, None]) / p.R[:, None, :]
    return torch.where(free, u_free, u_fixed)


def _gradient(p: TrackingQp, chain: _Chain, u: Tensor) -> Tensor:
    """(B,T,2) gradient R u + s + b λ of the objective at u (λ the costate)."""
    x = chain.propagate((p.b * u).sum(-1) + p.f, p.x0)
    lam = p.O[:, None] * chain.adjoint(x - p.r)
    return p.R[:, None, :] * u + p.s + p.b * lam[:, :, None]


def _decrease(p: TrackingQp, chain: _Chain, grad: Tensor, step: Tensor) -> Tensor:
    """(B,) J(u) − J(u + step) = −gᵀΔ − ½ΔᵀHΔ, free of the cancellation in J(u) − J(u + Δ)."""
    dx = chain.propagate((p.b * step).sum(-1), torch.zeros_like(p.x0))
    quad = p.O * (dx * dx).sum(1) + (p.R[:, None, :] * step * step).sum((1, 2))
    return -(grad * step).sum((1, 2)) - 0.5 * quad


def _hessian_diagonal(p: TrackingQp, chain: _Chain) -> Tensor:
    """(B,T,2) diag of the condensed Hessian: R_c + O b_kc² Σ_{j≥k} M[j,k]²."""
    col_sq = chain.adjoint(torch.ones_like(p.A), A=p.A * p.A)
    return p.R[:, None, :] + p.O[:, None, None] * p.b * p.b * col_sq[:, :, None]


def _natural_residual(u: Tensor, grad: Tensor, h_diag: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """(B,) max |u − Π(u − g/diag H)| in kW; zero exactly at the KKT point."""
    step = torch.minimum(torch.maximum(u - grad / h_diag, lo), hi)
    return (u - step).abs().amax(dim=(1, 2))


def effective_tolerance(tol: float, p: TrackingQp) -> Tensor:
    """(B,) residual tolerance in kW: ``tol`` floored at what the dtype can resolve."""
    scale = 1.0 + torch.maximum(p.lo.abs(), p.hi.abs()).amax(dim=(1, 2))
    return max(tol, _RESOLVABLE * torch.finfo(p.b.dtype).eps) * scale


# ---------------------------------------------------------------------------------------
# Projected Newton iterations (no autograd) and the differentiable replay.


def _iterate(
    p: TrackingQp, u_init: Tensor | None, tol: float, max_iter: int, dense: bool
) -> tuple[Tensor, int]:
    """Projected Newton on the box QP; returns the converged u and the iteration count."""
    B = p.A.shape[0]
    lo, hi = p.lo, p.hi
    if u_init is None:
        all_free = torch.ones_like(p.b, dtype=torch.bool)
        u0 = _reduced_solve(p, all_free, torch.zeros_like(p.b), dense)
    else:
        u0 = u_init
    u_all = torch.minimum(torch.maximum(u0, lo), hi)
    tol_all = effective_tolerance(tol, p)

    work = torch.arange(B, device=p.A.device)
    sub, u, tol_w = p, u_all, tol_all
    chain = _Chain(sub.A, dense)
    h_diag = _hessian_diagonal(sub, chain)
    iterations = 0
    worst = float("nan")
    while True:
        grad = _gradient(sub, chain, u)
        res = _natural_residual(u, grad, h_diag, sub.lo, sub.hi)
        done = res <= tol_w
        if bool(done.all()):
            u_all = u_all.index_copy(0, work, u)
            return u_all, iterations
        if iterations >= max_iter or not bool(torch.isfinite(res).all()):
            worst = float(res[~done].max())
            raise MpcConvergenceError(
                f"MPC QP did not converge in {iterations} iteration(s): "
                f"{int((~done).sum())} of {B} building(s) above tolerance "
                f"(worst scaled residual {worst:.3g} kW)",
                iterations=iterations,
                n_unconverged=int((~done).sum()),
                residual=worst,
            )
        n_done = int(done.sum())
        if len(work) >= _SHRINK_MIN_BATCH and n_done >= _SHRINK_FRACTION * len(work):
            u_all = u_all.index_copy(0, work, u)
            keep = (~done).nonzero()[:, 0]
            work = work.index_select(0, keep)
            sub = p.select(work)
            chain = _Chain(sub.A, dense and len(work) <= _DENSE_MAX_BATCH)
            dense = chain.M is not None
            h_diag, tol_w = h_diag.index_select(0, keep), tol_w.index_select(0, keep)
            u, grad, res = (t.index_select(0, keep) for t in (u, grad, res))
            done = torch.zeros_like(res, dtype=torch.bool)
        iterations += 1

        # Bertsekas' ε-active set: near a bound with the gradient pushing outwards.
        eps = res.clamp(max=_EPS_ACTIVE)[:, None, None]
        clamped = ((u <= sub.lo + eps) & (grad > 0)) | ((u >= sub.hi - eps) & (grad < 0))
        # The Newton step solves the QP in the step itself (linear term g, no drive), so
        # rounding in the solve shrinks with g: iterative refinement for free.
        zero_f, zero_x0 = torch.zeros_like(sub.f), torch.zeros_like(sub.x0)
        step_qp = TrackingQp(
            sub.A, sub.b, zero_f, zero_x0, sub.O, sub.R, zero_f, grad, sub.lo, sub.hi
        )
        u_newton = u + _reduced_solve(step_qp, ~clamped, torch.zeros_like(u), dense)
        diag_step = torch.minimum(torch.maximum(u - grad / h_diag, sub.lo), sub.hi)
        target = torch.where(clamped, diag_step, u_newton)
        direction = (target - u) * (~done).to(u.dtype)[:, None, None]

        alpha = torch.ones_like(res)
        pending = ~done
        u_next = u
        for _ in range(_MAX_BACKTRACKS):
            trial = u + alpha[:, None, None] * direction
            trial = torch.minimum(torch.maximum(trial, sub.lo), sub.hi)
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
    dense = p.A.shape[0] <= _DENSE_MAX_BATCH
    centred = _centred(p)
    with torch.no_grad():
        u_star, iterations = _iterate(
            centred.detach(), None if u_init is None else u_init.detach(), tol, max_iter, dense
        )
    at_lo = u_star <= p.lo.detach()
    at_hi = u_star >= p.hi.detach()
    bound = torch.where(at_lo, p.lo, p.hi)
    u_fixed = torch.where(at_lo | at_hi, bound, torch.zeros_like(bound))
    u_replay = _reduced_solve(centred, ~(at_lo | at_hi), u_fixed, dense)
    # The value is the refined iterate (the one-shot replay is less accurate in float32);
    # the derivative is the replay's, i.e. that of the KKT system of the final active set.
    u = u_star + (u_replay - u_replay.detach())
    err = _Chain(p.A, dense).propagate((p.b * u).sum(-1) + centred.f, centred.x0)
    return QpResult(u=u, x=err + p.r, iterations=iterations)


def _centred(p: TrackingQp) -> TrackingQp:
    """The same QP in the tracking error e_k = X_k − r_k (target 0, e_{-1} = 0).

    e_k = A_k e_{k-1} + b_k·u_k + f'_k with f'_k = f_k + A_k r_{k-1} − r_k (r_{-1} = x0).
    Iterating on errors of a few °C rather than temperatures near 20 °C keeps rounding in
    the gradient small, which float32 needs.
    """
    previous = torch.cat([p.x0[:, None], p.r[:, :-1]], dim=1)
    f = p.f + p.A * previous - p.r
    zero_x0 = torch.zeros_like(p.x0)
    return TrackingQp(p.A, p.b, f, zero_x0, p.O, p.R, torch.zeros_like(p.r), p.s, p.lo, p.hi)
