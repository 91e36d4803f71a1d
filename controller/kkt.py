r"""Implicit differentiation of the MPC's optimum through the KKT system of its active set.

With the final active set fixed — free controls F, the others held at their (given)
bound values ū — the optimum solves, in the tracking error e = X − r (see
:mod:`controller.qp`),

.. math::

    K\mu = y,\quad K = LL^\top + O\,\mathrm{diag}\,\beta,\quad
    y = \textstyle\sum_{c\notin F} b_c\bar u_c + f' - \sigma,\qquad
    u_F = -(s + O b\mu)/R,\quad e = L^\top\mu,

with :math:`\beta = \sum_{c\in F} b_c^2/R_c` and :math:`\sigma = \sum_{c\in F} b_c s_c/R_c`.
:class:`_KktReplay` is that map as a single autograd node. Its forward solves nothing:
the converged u and e are the solution and μ = L⁻ᵀe = Mᵀe. Its backward factorises K once,
solves with it (K is symmetric) and applies the chain rule through the few elementwise
formulas above — no gradient flows through the solver's iterations (Amos et al. 2018,
Sec. 4).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from controller.chain import factor_tridiag, solve_factored
from controller.threads import single_thread_if_small


def _lagrange_diag(A: Tensor, o_w: Tensor, beta: Tensor) -> Tensor:
    """(B, T) diagonal of K: 1 (k = 0), 1 + A_k² (k ≥ 1), plus O·β (O = ``o_w``)."""
    a_next = A[:, 1:]
    base = torch.cat([torch.ones_like(A[:, :1]), 1.0 + a_next * a_next], dim=1)
    return torch.addcmul(base, o_w[:, None], beta)


class _KktReplay(torch.autograd.Function):
    """(u, e) of the free-set KKT system at the converged (u, e, μ) given as values."""

    @staticmethod
    def forward(
        ctx: Any,
        A: Tensor,
        b: Tensor,
        f: Tensor,
        o_w: Tensor,
        R: Tensor,
        s: Tensor,
        u_fixed: Tensor,
        free: Tensor,
        dense: bool,
        u_value: Tensor,
        e_value: Tensor,
        mu_value: Tensor,
    ) -> tuple[Tensor, Tensor]:
        # Nothing to solve here: the optimum is known; the backward needs only K's factor.
        ctx.dense = dense
        ctx.save_for_backward(A, b, o_w, R, s, free, u_value, mu_value)
        return u_value.clone(), e_value.clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g_u: Tensor, g_e: Tensor) -> tuple[Tensor | None, ...]:
        with single_thread_if_small(g_u.shape[0]):
            return _backward(ctx, g_u, g_e)


def _backward(ctx: Any, g_u: Tensor, g_e: Tensor) -> tuple[Tensor | None, ...]:
    """Gradients of (u, e) through the KKT system of the active set (module docstring)."""
    A, b, o_w, R, s, free, u, mu = ctx.saved_tensors
    m = free.to(A.dtype)
    fixed = 1.0 - m
    a_next = A[:, 1:]
    beta = (m * b * b / R).sum(-1)
    factor = factor_tridiag(_lagrange_diag(A, o_w, beta), -a_next, ctx.dense)
    # e_k = μ_k − A_{k+1} μ_{k+1}
    g_mu = g_e.clone()
    g_mu[:, 1:] -= a_next * g_e[:, :-1]
    g_A = torch.zeros_like(A)
    g_A[:, 1:] = -g_e[:, :-1] * mu[:, 1:]
    # u_F = −(s + O b μ)/R
    w = m * g_u / R
    g_s = -w
    g_b = -w * (o_w[:, None] * mu)[:, :, None]
    g_mu -= o_w[:, None] * (w * b).sum(-1)
    g_O = -(w * b * mu[:, :, None]).sum((1, 2))
    g_R = -(w * u).sum(1, keepdim=True)
    # μ = K⁻¹ y with K symmetric: ȳ = K⁻¹ μ̄, K̄ = −ȳ μᵀ on the three bands.
    g_y = solve_factored(factor, g_mu)
    g_diag = -g_y * mu
    g_off = -(g_y[:, 1:] * mu[:, :-1] + g_y[:, :-1] * mu[:, 1:])
    g_O = g_O + (g_diag * beta).sum(1)
    g_beta = o_w[:, None] * g_diag
    g_A[:, 1:] += 2.0 * a_next * g_diag[:, 1:] - g_off
    # y = Σ_fixed b ū + f − σ, σ = Σ_free b s / R, β = Σ_free b² / R
    g_y3 = g_y[:, :, None]
    g_u_fixed = fixed * (g_u + b * g_y3)
    g_b = g_b + fixed * u * g_y3
    m_over_r = m / R
    g_b = g_b + m_over_r * (2.0 * b * g_beta[:, :, None] - s * g_y3)
    g_s = g_s - m_over_r * b * g_y3
    g_R = g_R + (m_over_r / R * b * (s * g_y3 - b * g_beta[:, :, None])).sum(1, keepdim=True)
    return g_A, g_b, g_y, g_O, g_R, g_s, g_u_fixed, None, None, None, None, None


def kkt_replay(
    A: Tensor,
    b: Tensor,
    f: Tensor,
    o_w: Tensor,
    R: Tensor,
    s: Tensor,
    u_fixed: Tensor,
    free: Tensor,
    dense: bool,
    u_value: Tensor,
    e_value: Tensor,
    mu_value: Tensor,
) -> tuple[Tensor, Tensor]:
    """u (B,T,2) and e (B,T) with the values of the converged solve (``u_value``,
    ``e_value`` and μ = Mᵀe, ``mu_value``) and the derivatives of the KKT system of the
    active set ``free``.

    Parameters
    ----------
    A, f:
        (B, T) transitions and error drive f'.
    b, s:
        (B, T, 2) input gains and linear control cost.
    o_w:
        (B,) state weight O.
    R:
        (B, 1, 2) control weights.
    u_fixed:
        (B, T, 2) values of the controls outside ``free`` (their bounds).
    free:
        (B, T, 2) bool, the free controls.
    dense:
        Use the dense (small-batch) tridiagonal factorisation.
    """
    u, e = _KktReplay.apply(A, b, f, o_w, R, s, u_fixed, free, dense, u_value, e_value, mu_value)
    return u, e
