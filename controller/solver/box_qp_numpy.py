r"""The MPC's projected Newton iterations for a handful of buildings, in NumPy.

Derivations and details: docs/solver.md, "Projected Newton in NumPy (small batches)".
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from scipy.linalg import lapack
from torch import Tensor

from controller.solver import thresholds
from controller.solver.convergence import (
    ARMIJO,
    BACKTRACK,
    EPS_ACTIVE,
    MAX_BACKTRACKS,
    RESOLVABLE,
    non_finite,
    not_converged,
)
from controller.solver.problem import TrackingQp

Array = np.ndarray


def applies(t: Tensor) -> bool:
    """Whether a batch of problems with tensors like ``t`` (B, ...) takes the NumPy path
    (iterations and KKT backward): a handful of buildings on the CPU."""
    return t.shape[0] <= thresholds.NUMPY_MAX_BATCH and t.device.type == "cpu"


@functools.lru_cache(maxsize=32)
def _lower_masks(T: int) -> tuple[Array, Array]:
    """(T, T) bool masks of the strictly lower and the lower triangle (read-only)."""
    strict, lower = np.tri(T, T, -1, dtype=bool), np.tri(T, T, dtype=bool)
    strict.flags.writeable = lower.flags.writeable = False
    return strict, lower


def transition_matrix(A: Array) -> Array:
    """(B, T, T) lower-triangular M with M[k, j] = Π_{i=j+1..k} A_i (as in torch)."""
    strict, lower = _lower_masks(A.shape[1])
    W = np.where(strict, A[:, :, None], A.dtype.type(1.0))
    return np.where(lower, np.cumprod(W, axis=1), A.dtype.type(0.0))


def tridiag_solve(diag: Array, off: Array, rhs: Array) -> Array:
    """(B, T) K⁻¹ rhs for the SPD tridiagonal K = tridiag(off, diag, off), by LAPACK's
    ``?ptsv`` per building (NaN for a building whose K is not positive definite, which
    happens only for overflowed problems and then raises the typed error)."""
    ptsv = lapack.dptsv if diag.dtype == np.float64 else lapack.sptsv
    out = np.empty_like(rhs)
    for i in range(diag.shape[0]):
        x, info = ptsv(diag[i], off[i], rhs[i])[2:]
        out[i] = x if info == 0 else np.nan
    return out


def _matvec(H: Array, v: Array) -> Array:
    """(B, T, 2) H v for H (B, 2T, 2T) on the flat controls."""
    return np.matmul(H, v.reshape(v.shape[0], -1, 1)).reshape(v.shape)


def _clip(u: Array, lo: Array, hi: Array) -> Array:
    # Cheaper than np.clip for small arrays; the same values (lo ≤ hi).
    return np.minimum(np.maximum(u, lo), hi)


class _Problem:
    """The condensed QP of a few buildings in the tracking error (see the module doc).

    Given A (B, T), b (B, T, 2), the drive f' (B, T), O (B,), R (B, 1, 2) and s (B, T, 2):
    M (B, T, T); H (B, 2T, 2T), its diagonal h_diag and c (B, T, 2); the bands of L Lᵀ,
    base (B, T) and off (B, T-1); b/R and b²/R for the Newton step.
    """

    def __init__(self, A: Array, b: Array, drive: Array, o_w: Array, R: Array, s: Array):
        B, T = A.shape
        n = 2 * T
        self.b, self.R, self.drive = b, R, drive
        self.zero = A.dtype.type(0.0)
        self.o_col = o_w[:, None]
        # Negated once: x / (−R) and Σ(−w) are exactly −(x / R) and −Σw.
        self.neg_R = -R
        b_over_r = b / R
        self.neg_b_over_r = -b_over_r
        self.b2_over_r = b_over_r * b
        self.M = transition_matrix(A)
        G = (self.M[:, :, :, None] * b[:, None, :, :]).reshape(B, T, n)
        Gt = G.transpose(0, 2, 1)
        self.H = o_w[:, None, None] * (Gt @ G)
        diagonal = self.H.reshape(B, n * n)[:, :: n + 1]  # a view of H's diagonal
        self.h_diag = diagonal.reshape(B, T, 2) + R
        diagonal[...] = self.h_diag.reshape(B, n)
        free_err = np.matmul(self.M, drive[:, :, None])
        self.c = (o_w[:, None, None] * (Gt @ free_err)).reshape(B, T, 2) + s
        a_next = A[:, 1:]
        self.base = np.ones_like(A)
        self.base[:, 1:] += a_next * a_next
        self.off = -a_next

    def step(self, free: Array, s: Array, drive: Array | None) -> Array:
        """Minimiser over the free controls with the others at 0 for the linear cost s
        and error drive ``drive`` (None: zero): one tridiagonal solve in μ, as
        :meth:`controller.solver.newton.Structured._solve`."""
        rhs = (np.where(free, self.neg_b_over_r, self.zero) * s).sum(-1)
        if drive is not None:
            rhs = rhs + drive
        diag = self.base + self.o_col * np.where(free, self.b2_over_r, self.zero).sum(-1)
        mu = tridiag_solve(diag, self.off, rhs)
        u_free = (s + self.b * (self.o_col * mu)[:, :, None]) / self.neg_R
        return np.where(free, u_free, self.zero)


def solve(
    p: TrackingQp, u_init: Tensor | None, tol: float, max_iter: int
) -> tuple[Tensor, Tensor, Tensor, int]:
    """Minimiser of the tracking QP ``p`` (:class:`controller.solver.box_qp.TrackingQp`, CPU
    tensors, B ≤ :data:`~controller.solver.thresholds.NUMPY_MAX_BATCH`), without autograd.

    Parameters
    ----------
    p:
        The problems; their values are read, gradients are not tracked.
    u_init:
        Optional (B, T, 2) warm start (detached).
    tol, max_iter:
        As in :func:`controller.solver.box_qp.solve_box_qp`.

    Returns
    -------
    u, e, mu, iterations
        u (B, T, 2), the tracking error e = X − r (B, T), μ = Mᵀe (B, T) and the number
        of projected Newton iterations.

    Raises
    ------
    MpcConvergenceError
        As :func:`controller.solver.box_qp.solve_box_qp`.
    """
    A, b, f, x0, o_w, R, r, s, lo, hi = (
        t.detach().numpy() for t in (p.A, p.b, p.f, p.x0, p.O, p.R, p.r, p.s, p.lo, p.hi)
    )
    start = None if u_init is None else u_init.detach().numpy()
    # Overflow in an extreme problem shows as a non-finite residual, a typed error.
    with np.errstate(all="ignore"):
        # f'_k = f_k + A_k r_{k-1} − r_k (r_{-1} = x0), the drive of e = X − r.
        drive = f + A * np.concatenate([x0[:, None], r[:, :-1]], axis=1) - r
        q = _Problem(A, b, drive, o_w, R[:, None, :], s)
        if start is None:
            start = q.step(np.ones(b.shape, dtype=bool), s, drive)
        scale = 1.0 + np.maximum(np.abs(lo), np.abs(hi)).max(axis=(1, 2))
        tol_w = max(tol, RESOLVABLE * float(np.finfo(A.dtype).eps)) * scale
        u, iterations = _iterate(q, lo, hi, _clip(start, lo, hi), tol_w, max_iter)
        e = np.matmul(q.M, ((b * u).sum(-1) + drive)[:, :, None])
        mu = np.matmul(q.M.transpose(0, 2, 1), e)
    return (
        torch.from_numpy(u),
        torch.from_numpy(e[:, :, 0]),
        torch.from_numpy(mu[:, :, 0]),
        iterations,
    )


def _iterate(
    q: _Problem, lo: Array, hi: Array, u: Array, tol_w: Array, max_iter: int
) -> tuple[Array, int]:
    """Projected Newton from u (B, T, 2), as :func:`controller.solver.box_qp._iterate`; the
    converged u and the iteration count."""
    B = u.shape[0]
    zero = u.dtype.type(0.0)
    iterations = 0
    while True:
        grad = _matvec(q.H, u) + q.c
        # The projected diagonally scaled gradient step: the residual, and the step of
        # the ε-active controls below.
        diag_step = _clip(u - grad / q.h_diag, lo, hi) - u
        res = np.abs(diag_step).max(axis=(1, 2))
        done = res <= tol_w
        n_done = int(done.sum())
        if n_done == B:
            return u, iterations
        if not np.isfinite(res.max()):  # NaN and inf propagate through the max
            raise non_finite(iterations, B - n_done, int((~np.isfinite(res)).sum()), B)
        if iterations >= max_iter:
            raise not_converged(iterations, B - n_done, B, float(res[~done].max()))
        iterations += 1

        # Bertsekas' ε-active set, as in controller.solver.box_qp._iterate.
        eps = np.minimum(res, EPS_ACTIVE)[:, None, None]
        clamped = ((u <= lo + eps) & (grad > 0)) | ((u >= hi - eps) & (grad < 0))
        newton = q.step(~clamped, grad, None)
        direction = np.where(clamped, diag_step, newton)
        if n_done:
            direction = np.where(done[:, None, None], zero, direction)

        alpha = res  # set to ones at the first backtrack
        pending = ~done
        u_next = u
        for attempt in range(MAX_BACKTRACKS):
            scaled = direction if attempt == 0 else alpha[:, None, None] * direction
            trial = _clip(u + scaled, lo, hi)
            step = trial - u
            # J(u) − J(u + Δ) = −gᵀΔ − ½ΔᵀHΔ, without cancellation.
            linear = -(grad * step).sum((1, 2))
            decrease = linear - 0.5 * (step * _matvec(q.H, step)).sum((1, 2))
            ok = pending & (decrease >= ARMIJO * linear)
            if attempt == 0 and ok.all():
                # The common case: every building takes the full step.
                u_next = trial
                break
            u_next = np.where(ok[:, None, None], trial, u_next)
            pending = pending & ~ok
            if not pending.any():
                break
            if attempt == 0:
                alpha = np.ones_like(res)
            alpha = np.where(pending, alpha * BACKTRACK, alpha)
        u = u_next
