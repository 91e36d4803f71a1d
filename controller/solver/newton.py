r"""The linear algebra of the MPC's projected Newton iterations, in two back-ends.

Derivations and details: docs/solver.md, "Projected Newton: the linear algebra".
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

from controller.solver import thresholds
from controller.solver.state_chain import Chain, adjoint_recursion, tridiag_solve


@dataclass(frozen=True)
class Centred:
    """The QP in the tracking error, with per-building constants the solves reuse.

    A, f (B, T): transitions and error drive f'; b, s, lo, hi (B, T, 2); O (B,);
    R (B, 1, 2); b_over_r = b/R; base_diag (B, T) and off (B, T-1): the bands of L Lᵀ.
    """

    A: Tensor
    b: Tensor
    f: Tensor
    O: Tensor  # noqa: E741 (the paper's name)
    R: Tensor
    s: Tensor
    lo: Tensor
    hi: Tensor
    b_over_r: Tensor
    base_diag: Tensor
    off: Tensor

    @classmethod
    def build(
        cls,
        A: Tensor,
        b: Tensor,
        f: Tensor,
        o_w: Tensor,
        R: Tensor,
        s: Tensor,
        lo: Tensor,
        hi: Tensor,
    ) -> Centred:
        """The centred QP with its per-building constants.

        Parameters
        ----------
        A, f:
            (B, T) transitions and error drive.
        b, s, lo, hi:
            (B, T, 2) input gains (°C/kW), linear costs (1/kW) and centred bounds (kW).
        o_w:
            (B,) comfort weight O, 1/°C².
        R:
            (B, 1, 2) power weights, 1/kW².
        """
        a_next = A[:, 1:]
        base_diag = torch.cat([torch.ones_like(A[:, :1]), 1.0 + a_next * a_next], dim=1)
        return cls(A, b, f, o_w, R, s, lo, hi, b / R, base_diag, -a_next)

    def select(self, idx: Tensor) -> Centred:
        """The buildings at ``idx``."""
        return Centred(*(getattr(self, f.name).index_select(0, idx) for f in fields(self)))

    def clip(self, u: Tensor) -> Tensor:
        """``u`` (B, T, 2) clipped to the box ``[lo, hi]``."""
        return torch.clamp(u, min=self.lo, max=self.hi)


def dot2(a: Tensor, b: Tensor) -> Tensor:
    """Σ_c a[..., c]·b[..., c] over the two controls."""
    if a.shape[0] <= thresholds.SMALL_BATCH:
        return (a * b).sum(-1)
    # For large batches a size-2 reduction is several times slower than two products.
    return torch.addcmul(a[..., 0] * b[..., 0], a[..., 1], b[..., 1])


class Structured:
    """Newton steps by one tridiagonal solve per building (any batch size)."""

    def __init__(self, q: Centred) -> None:
        self.q = q
        self.dense = q.A.shape[0] <= thresholds.DENSE_CHAIN_MAX_BATCH
        self.chain = Chain(q.A, self.dense)

    def select(self, keep: Tensor) -> Structured:
        """The back-end for the buildings ``keep`` selects."""
        return Structured(self.q.select(keep))

    def _solve(self, free: Tensor, s: Tensor, drive: Tensor | None) -> Tensor:
        """Minimiser over the free controls with the others at 0 (for the linear cost s
        and the error drive ``drive``, None meaning zero)."""
        q = self.q
        b_over_r = torch.where(free, q.b_over_r, 0.0)
        rhs = -dot2(b_over_r, s)
        if drive is not None:
            rhs = rhs + drive
        diag = torch.addcmul(q.base_diag, q.O[:, None], dot2(b_over_r, q.b))
        mu = tridiag_solve(diag, q.off, rhs, self.dense)
        u_free = -torch.addcmul(s, q.b, (q.O[:, None] * mu)[:, :, None]) / q.R
        return torch.where(free, u_free, 0.0)

    def unconstrained(self) -> Tensor:
        """(B, T, 2) the minimiser without bounds."""
        return self._solve(torch.ones_like(self.q.b, dtype=torch.bool), self.q.s, self.q.f)

    def newton(self, free: Tensor, grad: Tensor) -> Tensor:
        """Newton step on the free controls (the others still): a QP in the step itself,
        so rounding in the solve shrinks with the gradient (iterative refinement)."""
        return self._solve(free, grad, None)

    def gradient(self, u: Tensor) -> Tensor:
        """(B, T, 2) R u + s + b λ, λ = O Mᵀe the costate."""
        q = self.q
        err = self.chain.propagate(dot2(q.b, u) + q.f)
        lam = q.O[:, None] * self.chain.adjoint(err)
        return torch.addcmul(torch.addcmul(q.s, q.R, u), q.b, lam[:, :, None])

    def decrease(self, grad: Tensor, step: Tensor) -> tuple[Tensor, Tensor]:
        """(B,) J(u) − J(u + Δ) = −gᵀΔ − ½ΔᵀHΔ (no cancellation) and −gᵀΔ."""
        q = self.q
        dx = self.chain.propagate(dot2(q.b, step))
        quad = q.O * (dx * dx).sum(1) + (q.R * step * step).sum((1, 2))
        linear = -(grad * step).sum((1, 2))
        return linear - 0.5 * quad, linear

    def hessian_diagonal(self) -> Tensor:
        """(B, T, 2) R_c + O b_kc² Σ_{j≥k} M[j,k]²."""
        q = self.q
        if self.chain.M is not None:
            col_sq = (self.chain.M * self.chain.M).sum(1)
        else:
            col_sq = adjoint_recursion(q.A * q.A, torch.ones_like(q.A))
        return torch.addcmul(q.R, q.O[:, None, None] * q.b * q.b, col_sq[:, :, None])


class Condensed:
    """Newton steps with the dense condensed Hessian (a handful of buildings)."""

    def __init__(self, q: Centred, chain: Chain | None = None) -> None:
        self.q = q
        B, T = q.A.shape
        M = (chain if chain is not None and chain.M is not None else Chain(q.A, True)).M
        assert M is not None
        G = (M[:, :, :, None] * q.b[:, None, :, :]).reshape(B, T, 2 * T)
        self.free_err = (M @ q.f[:, :, None])[:, :, 0]
        r_diag = q.R.expand(B, T, 2).reshape(B, 2 * T)
        self.H = q.O[:, None, None] * (G.mT @ G) + torch.diag_embed(r_diag)
        self.c = q.O[:, None] * (G.mT @ self.free_err[:, :, None])[:, :, 0] + q.s.reshape(B, -1)

    def select(self, keep: Tensor) -> Condensed:
        """The back-end for the buildings ``keep`` selects."""
        return Condensed(self.q.select(keep))

    def _flat(self, u: Tensor) -> Tensor:
        return u.reshape(u.shape[0], -1)

    def _newton_flat(self, free: Tensor, rhs: Tensor) -> Tensor:
        """Solve H_FF d_F = rhs_F with d = 0 outside F (free, rhs flat (B, 2T))."""
        pair = free[:, :, None] & free[:, None, :]
        H = torch.where(pair, self.H, 0.0) + torch.diag_embed((~free).to(self.H.dtype))
        L = torch.linalg.cholesky_ex(H)[0]
        return torch.cholesky_solve(torch.where(free, rhs, 0.0)[:, :, None], L)[:, :, 0]

    def unconstrained(self) -> Tensor:
        """(B, T, 2) minimiser without bounds."""
        free = torch.ones_like(self.c, dtype=torch.bool)
        return self._newton_flat(free, -self.c).reshape(self.q.b.shape)

    def newton(self, free: Tensor, grad: Tensor) -> Tensor:
        """(B, T, 2) Newton step on the ``free`` controls for the gradient ``grad`` (0 on
        the others)."""
        step = self._newton_flat(self._flat(free), -self._flat(grad))
        return step.reshape(grad.shape)

    def gradient(self, u: Tensor) -> Tensor:
        """(B, T, 2) gradient of the objective at ``u``."""
        g = (self.H @ self._flat(u)[:, :, None])[:, :, 0] + self.c
        return g.reshape(u.shape)

    def decrease(self, grad: Tensor, step: Tensor) -> tuple[Tensor, Tensor]:
        """(B,) decrease of the objective along ``step`` from a point with gradient ``grad``, and
        its linear part.
        """
        d = self._flat(step)
        quad = (d * (self.H @ d[:, :, None])[:, :, 0]).sum(1)
        linear = -(self._flat(grad) * d).sum(1)
        return linear - 0.5 * quad, linear

    def hessian_diagonal(self) -> Tensor:
        """(B, T, 2) diagonal of the Hessian."""
        return torch.diagonal(self.H, dim1=1, dim2=2).reshape(self.q.b.shape)


Backend = Structured | Condensed


def backend_for(q: Centred, chain: Chain) -> Backend:
    """The faster back-end for this batch size."""
    if q.A.shape[0] <= thresholds.SMALL_BATCH:
        return Condensed(q, chain)
    return Structured(q)
