r"""Implicit differentiation of the MPC's optimum through the KKT system of its active set.

Derivations and details: docs/solver.md, "KKT sensitivities".
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from controller.solver import box_qp_numpy as small_qp
from controller.solver import sensitivity_numpy as small_kkt
from controller.solver.state_chain import factor_tridiag, solve_factored
from controller.solver.threads import single_thread_if_small


def _lagrange_diag(A: Tensor, o_w: Tensor, beta: Tensor) -> Tensor:
    """(B, T) diagonal of K: 1 (k = 0), 1 + A_k² (k ≥ 1), plus O·β (O = ``o_w``)."""
    a_next = A[:, 1:]
    base = torch.cat([torch.ones_like(A[:, :1]), 1.0 + a_next * a_next], dim=1)
    return torch.addcmul(base, o_w[:, None], beta)


class _KktReplay(torch.autograd.Function):
    """(u, X) of the free-set KKT system at the converged (u, e, μ) given as values."""

    @staticmethod
    def forward(
        ctx: Any,
        A: Tensor,
        b: Tensor,
        f: Tensor,
        x0: Tensor,
        o_w: Tensor,
        R: Tensor,
        r: Tensor,
        s: Tensor,
        lo: Tensor,
        hi: Tensor,
        at_lo: Tensor,
        free: Tensor,
        dense: bool,
        u_value: Tensor,
        e_value: Tensor,
        mu_value: Tensor,
    ) -> tuple[Tensor, Tensor]:
        # Nothing to solve here: the optimum is known; the backward needs only K's factor.
        ctx.dense = dense
        ctx.save_for_backward(A, b, x0, o_w, R, r, s, at_lo, free, u_value, mu_value)
        return u_value.clone(), e_value + r

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx: Any, g_u: Tensor, g_x: Tensor) -> tuple[Tensor | None, ...]:
        B = g_u.shape[0]
        if small_qp.applies(g_u):
            grads = small_kkt.backward(ctx.saved_tensors, g_u, g_x, ctx.needs_input_grad)
        else:
            with single_thread_if_small(B):
                grads = _backward(ctx, g_u, g_x)
        return (*grads, None, None, None, None, None, None)


def _backward(ctx: Any, g_u: Tensor, g_x: Tensor) -> tuple[Tensor, ...]:
    """Gradients of (u, X) through the KKT system of the active set (docs/solver.md):
    those of A, b, f, x0, O, R, r, s, lo, hi."""
    A, b, x0, o_w, R2, r, s, at_lo, free, u, mu = ctx.saved_tensors
    R = R2[:, None, :]
    g_e = g_x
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
    g_R = -(w * u).sum(1)
    # μ = K⁻¹ y with K symmetric: ȳ = K⁻¹ μ̄, K̄ = −ȳ μᵀ on the three bands.
    g_y = solve_factored(factor, g_mu)
    g_diag = -g_y * mu
    g_off = -(g_y[:, 1:] * mu[:, :-1] + g_y[:, :-1] * mu[:, 1:])
    g_O = g_O + (g_diag * beta).sum(1)
    g_beta = o_w[:, None] * g_diag
    g_A[:, 1:] += 2.0 * a_next * g_diag[:, 1:] - g_off
    # y = Σ_fixed b ū + f' − σ, σ = Σ_free b s / R, β = Σ_free b² / R
    g_y3 = g_y[:, :, None]
    g_u_fixed = fixed * (g_u + b * g_y3)
    g_b = g_b + fixed * u * g_y3
    m_over_r = m / R
    g_b = g_b + m_over_r * (2.0 * b * g_beta[:, :, None] - s * g_y3)
    g_s = g_s - m_over_r * b * g_y3
    g_R = g_R + (m_over_r / R * b * (s * g_y3 - b * g_beta[:, :, None])).sum(1)
    # f'_k = f_k + A_k r_{k-1} − r_k (r_{-1} = x0); X = e + r; ū = lo where at_lo, else hi.
    g_A = g_A + g_y * torch.cat([x0[:, None], r[:, :-1]], dim=1)
    g_r = g_x - g_y
    g_r[:, :-1] += g_y[:, 1:] * a_next
    g_lo = torch.where(at_lo, g_u_fixed, 0.0)
    return g_A, g_b, g_y, g_y[:, 0] * A[:, 0], g_O, g_R, g_r, g_s, g_lo, g_u_fixed - g_lo


def kkt_replay(
    A: Tensor,
    b: Tensor,
    f: Tensor,
    x0: Tensor,
    o_w: Tensor,
    R: Tensor,
    r: Tensor,
    s: Tensor,
    lo: Tensor,
    hi: Tensor,
    at_lo: Tensor,
    free: Tensor,
    dense: bool,
    u_value: Tensor,
    e_value: Tensor,
    mu_value: Tensor,
) -> tuple[Tensor, Tensor]:
    """u (B,T,2) and X = e + r (B,T) with the values of the converged solve (``u_value``,
    ``e_value`` and μ = Mᵀe, ``mu_value``) and the derivatives of the KKT system of the
    active set ``free``, one autograd node from the problem's own tensors.

    Parameters
    ----------
    A, f, r:
        (B, T) transitions, affine drive (°C) and target (°C) of :class:`TrackingQp`.
    b, s, lo, hi:
        (B, T, 2) input gains, linear control cost and bounds.
    x0, o_w:
        (B,) initial temperature and state weight O.
    R:
        (B, 2) control weights.
    at_lo, free:
        (B, T, 2) bool: the controls held at their lower bound (the others outside
        ``free`` at their upper bound) and the free controls.
    dense:
        Use the dense (small-batch) tridiagonal factorisation in the torch backward.
    u_value, e_value, mu_value:
        The converged solve's controls (B, T, 2) kW, tracking error e (B, T) °C and
        multipliers μ = Mᵀe (B, T), taken as the node's values.

    Returns
    -------
    tuple of Tensor
        u (B, T, 2) kW and X (B, T) °C, differentiable with respect to the problem's
        tensors.
    """
    u, x = _KktReplay.apply(
        A, b, f, x0, o_w, R, r, s, lo, hi, at_lo, free, dense, u_value, e_value, mu_value
    )
    return u, x
