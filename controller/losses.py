r"""The imitation loss of Eq. 6.

.. math::

    \mathcal{L}_{imit} = \mathcal{L}_{state} + \lambda\,\mathcal{L}_{action},\quad
    \mathcal{L}_{state} = \frac1M \sum_k \lVert x_{k+1} - x^*_{k+1}\rVert^2,\quad
    \mathcal{L}_{action} = \frac1M \sum_k \lVert u_k - u^*_k \rVert^2

averaged over the M (building, hour) pairs that are observed; the action norm sums the
heat-pump and backup-heater components.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

__all__ = ["ImitationLoss", "imitation_loss"]


class ImitationLoss(NamedTuple):
    """Scalar tensors: total = state + λ·action (°C² and kW² respectively)."""

    total: Tensor
    state: Tensor
    action: Tensor


def imitation_loss(
    x_pred_c: Tensor,
    x_obs_c: Tensor,
    u_pred_kw: Tensor,
    u_obs_kw: Tensor,
    lam: float,
    mask: Tensor | None = None,
) -> ImitationLoss:
    """Eq. 6 over (B, T) predictions and observations.

    Parameters
    ----------
    x_pred_c, x_obs_c:
        (B, T) predicted and observed temperature at the end of each hour, °C.
    u_pred_kw, u_obs_kw:
        (B, T, 2) predicted and observed powers, kW.
    lam:
        λ, weight of the action term (≥ 0).
    mask:
        Optional (B, T) bool, True where the hour is observed; missing hours contribute
        nothing (their observations may be NaN). With no observed hour both terms are 0.

    Returns
    -------
    ImitationLoss
        ``total``, ``state`` and ``action`` as 0-d tensors.
    """
    if x_pred_c.ndim != 2:
        raise ValueError(f"x_pred_c: expected shape (B, T), got {tuple(x_pred_c.shape)}")
    B, T = x_pred_c.shape
    for name, value, shape in (
        ("x_obs_c", x_obs_c, (B, T)),
        ("u_pred_kw", u_pred_kw, (B, T, 2)),
        ("u_obs_kw", u_obs_kw, (B, T, 2)),
    ):
        if tuple(value.shape) != shape:
            raise ValueError(f"{name}: expected shape {shape}, got {tuple(value.shape)}")
    if not lam >= 0:
        raise ValueError(f"lam: must be ≥ 0, got {lam}")
    if mask is None:
        keep = torch.ones(B, T, dtype=torch.bool, device=x_pred_c.device)
    else:
        if tuple(mask.shape) != (B, T) or mask.dtype != torch.bool:
            raise ValueError(
                f"mask: expected a bool tensor of shape {(B, T)}, "
                f"got {mask.dtype} {tuple(mask.shape)}"
            )
        keep = mask
    count = keep.sum().clamp(min=1).to(x_pred_c.dtype)
    # where() rather than multiplication so that NaN in unobserved hours cannot leak.
    dx = torch.where(keep, x_pred_c - x_obs_c, torch.zeros_like(x_pred_c))
    du = torch.where(keep[:, :, None], u_pred_kw - u_obs_kw, torch.zeros_like(u_pred_kw))
    state = (dx * dx).sum() / count
    action = (du * du).sum() / count
    return ImitationLoss(total=state + lam * action, state=state, action=action)
