r"""Multi-step state-prediction loss :math:`\mathcal{L}_{state}` over windows with restarts.

Derivations and details: docs/learning.md, "The state loss".
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.learning.errors import LearningError
from controller.model.params import ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel, discretise


@dataclass(frozen=True)
class Prediction:
    """Predicted next temperatures and which of them count.

    Attributes
    ----------
    x_pred_c:
        (B, N−1) predicted temperature after transition k (zero where invalid), °C.
    residual_c:
        (B, N−1) ``x_pred − x_obs[k+1]`` on valid transitions, exactly 0 elsewhere, °C.
    valid:
        (B, N−1) bool, the transitions that enter the loss.
    """

    x_pred_c: Tensor
    residual_c: Tensor
    valid: Tensor

    def mse(self) -> Tensor:
        """(B,) mean squared residual over valid transitions, °C² (NaN with none valid)."""
        count = self.valid.sum(1).to(self.residual_c.dtype)
        return (self.residual_c**2).sum(1) / count


def predict(
    params: ThermalParams,
    data: HourlyData,
    window_h: int = 24,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> Prediction:
    """Roll the model out over ``data`` in windows of ``window_h`` transitions.

    Parameters
    ----------
    params:
        θ_state, fields (B,), possibly requiring grad.
    data:
        Hourly series (B, N) with N ≥ 2.
    window_h:
        Transitions per rollout window (≥ 1).
    dt_h, cop:
        Step length (hours) and COP model of Eq. 5.

    Returns
    -------
    Prediction
        Predictions, residuals and validity, each (B, N−1).
    """
    if window_h < 1:
        raise LearningError(f"window_h: must be ≥ 1, got {window_h}")
    if data.hours < 2:
        raise LearningError(f"data: need at least 2 hours, got {data.hours}")
    if params.batch_size != data.batch_size:
        raise LearningError(
            f"params: batch of {params.batch_size} buildings does not match "
            f"data's {data.batch_size}"
        )
    n = data.hours - 1
    dyn = discretise(params, data.t_out_c[:, :n], data.q_sol_wm2[:, :n], dt_h, cop)
    drive = (dyn.Bu * data.u_kw[:, :n]).sum(-1) + dyn.f  # (B, n)
    valid = data.valid_transitions()
    x_obs = data.t_in_c[:, :n]
    target = data.t_in_c[:, 1:]

    windows = -(-n // window_h)
    pad = windows * window_h - n

    def fold(t: Tensor, fill: float | bool) -> Tensor:
        padded = torch.nn.functional.pad(t, (0, pad), value=fill) if pad else t
        return padded.reshape(t.shape[0], windows, window_h)

    A_w, drive_w, x_obs_w = fold(dyn.A, 1.0), fold(drive, 0.0), fold(x_obs, 0.0)
    valid_w = fold(valid, False)
    preds = []
    x = x_obs_w[..., 0]
    for j in range(window_h):
        if j > 0:
            # Restart from the observation wherever the previous transition was invalid.
            x = torch.where(valid_w[..., j - 1], x, x_obs_w[..., j])
        x = A_w[..., j] * x + drive_w[..., j]
        preds.append(x)
    x_pred = torch.stack(preds, dim=-1).reshape(data.batch_size, windows * window_h)[:, :n]
    zero = torch.zeros((), dtype=x_pred.dtype)
    x_pred = torch.where(valid, x_pred, zero)
    residual = torch.where(valid, x_pred - target, zero)
    return Prediction(x_pred_c=x_pred, residual_c=residual, valid=valid)


def state_loss(
    params: ThermalParams,
    data: HourlyData,
    window_h: int = 24,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> Tensor:
    r"""(B,) :math:`\mathcal{L}_{state}` in °C²; see :func:`predict` for the arguments.

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    data:
        (B, N) hourly data.
    window_h:
        Rollout window in transitions (1: one-step).
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    """
    return predict(params, data, window_h, dt_h=dt_h, cop=cop).mse()
