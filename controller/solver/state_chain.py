r"""Batched scalar-chain recursions and SPD tridiagonal solves, the MPC's linear algebra.

A scalar LTV chain :math:`X_k = A_k X_{k-1} + w_k` (X_{-1} = 0) is :math:`X = M w` with
the lower-triangular :math:`M_{kj} = \prod_{i=j+1}^{k} A_i` and :math:`M^{-1} = L`, the
unit lower-bidiagonal matrix with :math:`L_{k,k-1} = -A_k`. Every operation has two
implementations with the same results: dense batched matrix products and LAPACK for small
batches (few, larger kernels win when the per-call overhead dominates) and a loop over
the horizon of (B,)-vector operations for large ones (O(T) work per building).
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor


@functools.lru_cache(maxsize=32)
def _lower_masks(T: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """(T, T) bool masks of the strictly lower and the lower triangle."""
    lower = torch.ones(T, T, dtype=torch.bool, device=device).tril()
    return lower.tril(-1), lower


def transition_matrix(A: Tensor) -> Tensor:
    """(B, T, T) lower-triangular M with M[k, j] = Π_{i=j+1..k} A_i."""
    strict, lower = _lower_masks(A.shape[1], A.device)
    W = torch.where(strict, A[:, :, None], 1.0)
    return torch.where(lower, torch.cumprod(W, dim=1), 0.0)


class Chain:
    """X = M w and λ = Mᵀ w for one batch of transitions A (B, T)."""

    def __init__(self, A: Tensor, dense: bool) -> None:
        self.A = A
        self.M = transition_matrix(A) if dense else None
        # The recursions walk time-major rows: contiguous (B,) slices are several times
        # faster to operate on than strided columns of a (B, T) tensor.
        self.A_rows = None if dense else A.T.contiguous()

    def propagate(self, w: Tensor) -> Tensor:
        """(B, T) states X_k = A_k X_{k-1} + w_k from X_{-1} = 0."""
        if self.M is not None:
            return (self.M @ w[:, :, None])[:, :, 0]
        assert self.A_rows is not None
        rows = w.T.contiguous()
        x = rows[0]
        xs = [x]
        for k in range(1, rows.shape[0]):
            x = torch.addcmul(rows[k], self.A_rows[k], x)
            xs.append(x)
        return torch.stack(xs, dim=1)

    def adjoint(self, w: Tensor) -> Tensor:
        """(B, T) costate λ = Mᵀw: λ_{T-1} = w_{T-1}, λ_k = w_k + A_{k+1} λ_{k+1}."""
        if self.M is not None:
            return (self.M.mT @ w[:, :, None])[:, :, 0]
        assert self.A_rows is not None
        return _adjoint_rows(self.A_rows, w.T.contiguous())


def _adjoint_rows(A_rows: Tensor, w_rows: Tensor) -> Tensor:
    T = w_rows.shape[0]
    lam = w_rows[T - 1]
    out = [lam]
    for k in range(T - 2, -1, -1):
        lam = torch.addcmul(w_rows[k], A_rows[k + 1], lam)
        out.append(lam)
    out.reverse()
    return torch.stack(out, dim=1)


def adjoint_recursion(A: Tensor, w: Tensor) -> Tensor:
    """(B, T) λ with λ_{T-1} = w_{T-1} and λ_k = w_k + A_{k+1} λ_{k+1}."""
    return _adjoint_rows(A.T.contiguous(), w.T.contiguous())


def factor_tridiag(diag: Tensor, off: Tensor, dense: bool) -> tuple[Tensor, ...]:
    """Cholesky factor of K = tridiag(off, diag, off): dense L, or time-major rows
    (1/l_k, e_k) of the bidiagonal factor (l_k on the diagonal, e_k below it)."""
    if dense:
        K = torch.diag_embed(diag) + torch.diag_embed(off, 1) + torch.diag_embed(off, -1)
        return (torch.linalg.cholesky_ex(K)[0],)
    d_rows, o_rows = diag.T.contiguous(), off.T.contiguous()
    inv_l = [torch.rsqrt(d_rows[0])]
    e = []
    for k in range(o_rows.shape[0]):
        ek = o_rows[k] * inv_l[-1]
        inv_l.append(torch.rsqrt(torch.addcmul(d_rows[k + 1], ek, ek, value=-1.0)))
        e.append(ek)
    return (torch.stack(inv_l), torch.stack(e) if e else o_rows)


def solve_factored(factor: tuple[Tensor, ...], rhs: Tensor) -> Tensor:
    """(B, T) K⁻¹ rhs from the factor of :func:`factor_tridiag`."""
    if len(factor) == 1:
        return torch.cholesky_solve(rhs[:, :, None], factor[0])[:, :, 0]
    inv_l, e = factor
    rows = rhs.T.contiguous()
    T = rows.shape[0]
    z = rows[0] * inv_l[0]
    zs = [z]
    for k in range(1, T):
        z = torch.addcmul(rows[k], e[k - 1], z, value=-1.0) * inv_l[k]
        zs.append(z)
    mu = zs[-1] * inv_l[-1]
    mus = [mu]
    for k in range(T - 2, -1, -1):
        mu = torch.addcmul(zs[k], e[k], mu, value=-1.0) * inv_l[k]
        mus.append(mu)
    mus.reverse()
    return torch.stack(mus, dim=1)


def tridiag_solve(diag: Tensor, off: Tensor, rhs: Tensor, dense: bool) -> Tensor:
    """Solve K μ = rhs for the SPD tridiagonal K, batched (no autograd of its own).

    Parameters
    ----------
    diag:
        (B, T) main diagonal.
    off:
        (B, T-1) sub- (= super-) diagonal, off[:, k] = K[k+1, k].
    rhs:
        (B, T) right-hand side.
    dense:
        Use one batched LAPACK Cholesky (small B) rather than the O(T) recursion.
    """
    return solve_factored(factor_tridiag(diag, off, dense), rhs)
