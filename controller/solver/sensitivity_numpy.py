r"""The backward of :func:`controller.solver.sensitivity.kkt_replay` for a handful of buildings, in
NumPy.

The same formulas as :func:`controller.solver.sensitivity._backward` — the adjoint of the KKT system
:math:`K\mu = y` of the final active set, :math:`\bar y = K^{-1}\bar\mu`, and the chain
rule through :math:`u_F = -(s + O b\mu)/R`, β, σ, f', X = e + r and ū — with the T × T
tridiagonal K solved by LAPACK (:func:`controller.solver.box_qp_numpy.tridiag_solve`). For
B ≤ :data:`~controller.solver.thresholds.NUMPY_MAX_BATCH` on the CPU its ~60 operations on (B, T, 2)
arrays cost a microsecond or two each in NumPy against several in torch (see
:mod:`controller.solver.box_qp_numpy`). The gradients are fresh arrays, shared with the returned
tensors; dtypes are those of the inputs.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from controller.solver import box_qp_numpy as small_qp


def backward(
    saved: tuple[Tensor, ...], g_u_t: Tensor, g_x_t: Tensor, needs: tuple[bool, ...]
) -> tuple[Tensor | None, ...]:
    """Gradients of A, b, f, x0, O, R, r, s, lo, hi (None where ``needs`` is False).

    Parameters
    ----------
    saved:
        The replay's saved tensors (A, b, x0, O, R, r, s, at_lo, free, u, μ).
    g_u_t:
        (B, T, 2) gradient ḡ_u of the output controls.
    g_x_t:
        (B, T) gradient ḡ_X of the output X.
    needs:
        Which inputs need a gradient.
    """
    A, b, x0, o_w, R2, r, s, at_lo, free, u, mu, g_u, g_e = (
        t.numpy() for t in (*saved, g_u_t, g_x_t)
    )
    need_A, need_b, _, need_x0, need_O, need_R, need_r, need_s, need_lo, need_hi = needs[:10]
    R = R2[:, None, :]
    m = free.astype(A.dtype)
    a_next = A[:, 1:]
    m_over_r = m / R
    beta = (m_over_r * b * b).sum(-1)
    diag = np.concatenate([np.ones_like(A[:, :1]), 1.0 + a_next * a_next], axis=1)
    diag += o_w[:, None] * beta
    # e_k = μ_k − A_{k+1} μ_{k+1}; u_F = −(s + O b μ)/R
    g_mu = g_e.copy()
    g_mu[:, 1:] -= a_next * g_e[:, :-1]
    w = m * g_u / R
    wb = w * b
    g_mu -= o_w[:, None] * wb.sum(-1)
    # μ = K⁻¹ y with K symmetric: ȳ = K⁻¹ μ̄, K̄ = −ȳ μᵀ on the three bands.
    g_y = small_qp.tridiag_solve(diag, -a_next, g_mu)
    g_y3 = g_y[:, :, None]
    g_diag = -g_y * mu
    g_beta = (o_w[:, None] * g_diag)[:, :, None]
    grads: list[np.ndarray | None] = [None] * 10
    grads[2] = g_y
    if need_A:
        g_A = np.zeros_like(A)
        g_A[:, 1:] = 2.0 * a_next * g_diag[:, 1:] - g_e[:, :-1] * mu[:, 1:]
        g_A[:, 1:] += g_y[:, 1:] * mu[:, :-1] + g_y[:, :-1] * mu[:, 1:]
        # f'_k = f_k + A_k r_{k-1} − r_k (r_{-1} = x0)
        g_A += g_y * np.concatenate([x0[:, None], r[:, :-1]], axis=1)
        grads[0] = g_A
    # y = Σ_fixed b ū + f' − σ, σ = Σ_free b s / R, β = Σ_free b² / R
    if need_b:
        g_b = -w * (o_w[:, None] * mu)[:, :, None] + (1.0 - m) * u * g_y3
        grads[1] = g_b + m_over_r * (2.0 * b * g_beta - s * g_y3)
    if need_x0:
        grads[3] = g_y[:, 0] * A[:, 0]
    if need_O:
        grads[4] = (g_diag * beta).sum(1) - (wb * mu[:, :, None]).sum((1, 2))
    if need_R:
        grads[5] = (m_over_r / R * b * (s * g_y3 - b * g_beta) - w * u).sum(1)
    if need_r:
        # X = e + r
        g_r = g_e - g_y
        g_r[:, :-1] += g_y[:, 1:] * a_next
        grads[6] = g_r
    if need_s:
        grads[7] = -w - m_over_r * b * g_y3
    if need_lo or need_hi:
        # ū = lo where at_lo, else hi
        g_u_fixed = (1.0 - m) * (g_u + b * g_y3)
        g_lo = np.where(at_lo, g_u_fixed, A.dtype.type(0.0))
        grads[8], grads[9] = g_lo, g_u_fixed - g_lo
    return tuple(None if g is None else torch.from_numpy(g) for g in grads)
