"""Batched Jacobians of per-building residual vectors by forward-mode differentiation.

For a map ``fn: (B, P) -> (B, M)`` whose row b depends only on row b of its input
(buildings are independent), P forward-mode JVPs with the tangent ``e_j`` repeated in
every row give all B Jacobians ``∂r_b/∂θ_b`` (M × P) at once; ``torch.func.vmap`` runs
the P of them as one batched forward pass.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import torch
from torch import Tensor


def _load_forward_ad() -> None:
    # torch loads its forward-mode decompositions lazily on the first dual tensor and, in
    # 2.13, that import trips torch's own deprecation of torch.jit.script. Load it once
    # with just that warning muted; the import is cached afterwards.
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore", message=".*torch.jit.script.*", category=DeprecationWarning
        )
        from torch._decomp import decompositions_for_jvp  # noqa: F401


def batched_jacobian(fn: Callable[[Tensor], Tensor], theta: Tensor) -> tuple[Tensor, Tensor]:
    """Residuals and their Jacobian for B independent problems.

    Parameters
    ----------
    fn:
        Maps θ (B, P) to residuals (B, M); row b may depend on θ row b only.
    theta:
        (B, P) point of evaluation (detached).

    Returns
    -------
    tuple of Tensor
        ``r`` (B, M) and ``J`` (B, M, P) with ``J[b, :, j] = ∂r_b/∂θ_{b,j}``.
    """
    _load_forward_ad()
    theta = theta.detach()
    n_params = theta.shape[1]
    tangents = torch.eye(n_params, dtype=theta.dtype)[:, None, :].expand(-1, theta.shape[0], -1)

    def column(tangent: Tensor) -> Tensor:
        return torch.func.jvp(fn, (theta,), (tangent,))[1]

    # vmap batches the P tangents into one forward pass: (P, B, M).
    columns = torch.func.vmap(column)(tangents)
    return fn(theta).detach(), columns.permute(1, 2, 0).detach()
