r"""Anomalous heat-pump hours, found by a robust rule on the model's one-step innovations.

Derivations and details: docs/learning.md, "Anomalous heat-pump hours".
"""

from __future__ import annotations

import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.learning.errors import LearningError
from controller.learning.state_loss import predict
from controller.model.params import ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel, discretise

THRESHOLD = 5.0
DEFICIT_FRACTION = 0.5
MAX_PER_DAY = 3
_DAY_HALF_H = 12
SIGMA_FLOOR_C = 0.01
HP_ON_KW = 1e-3
_MAD_TO_SIGMA = 1.4826


def _median(values: Tensor, valid: Tensor) -> Tensor:
    """(B,) median of each row over ``valid`` entries (NaN where none)."""
    masked = torch.where(valid, values, torch.full_like(values, float("nan")))
    return masked.nanmedian(dim=1).values


def anomalous_hours(
    params: ThermalParams,
    data: HourlyData,
    *,
    threshold: float = THRESHOLD,
    sigma_floor_c: float = SIGMA_FLOOR_C,
    deficit_fraction: float = DEFICIT_FRACTION,
    hp_on_kw: float = HP_ON_KW,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> Tensor:
    """Which heat-pump hours are anomalous (docs/learning.md) under θ_state ``params``.

    Never flags the last hour.

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    data:
        (B, N) hourly data.
    threshold:
        Robust z-score above which an hour is anomalous (inf turns the rule off).
    sigma_floor_c:
        Floor of the robust scale of the innovations, °C.
    deficit_fraction:
        Fraction of the expected heat-pump heating that must be missing.
    hp_on_kw:
        Heat-pump power above which an hour is a heat-pump hour, kW.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.

    Returns
    -------
    Tensor
        (B, N) bool, true for an anomalous hour.
    """
    B, N = data.batch_size, data.hours
    flagged = torch.zeros(B, N, dtype=torch.bool)
    if N < 2 or not threshold < float("inf"):
        return flagged
    with torch.no_grad():
        pred = predict(params, data, 1, dt_h=dt_h, cop=cop)
    e, valid = pred.residual_c, pred.valid
    m = _median(e, valid)
    mad = _median((e - m[:, None]).abs(), valid)
    sigma = torch.clamp(_MAD_TO_SIGMA * mad, min=sigma_floor_c)
    p_hp = data.u_kw[:, : N - 1, 0]
    dyn = discretise(params, data.t_out_c[:, : N - 1], data.q_sol_wm2[:, : N - 1], dt_h, cop)
    expected_c = dyn.Bu[..., 0].detach() * p_hp  # the heat pump's share of the step, °C
    outlier = e - m[:, None] > threshold * sigma[:, None]
    # The deficit of hour k over transitions k-1, k, k+1: with boundary temperatures
    # estimated from hourly means an hour's missing heat is spread over them (about ¼, ½,
    # ¼); with exact boundaries it is all in transition k. Residuals are 0 where invalid.
    local = e.clone()
    local[:, 1:] += e[:, :-1]
    local[:, :-1] += e[:, 1:]
    deficit = local >= deficit_fraction * expected_c
    hp_only = (p_hp > hp_on_kw) & (data.u_kw[:, : N - 1, 1] <= hp_on_kw)
    candidate = valid & hp_only & outlier & deficit & torch.isfinite(sigma)[:, None]
    flagged[:, : N - 1] = candidate & (_nearby(candidate, _DAY_HALF_H) <= MAX_PER_DAY)
    return flagged


def _nearby(flags: Tensor, half_h: int) -> Tensor:
    """(B, M) how many entries of ``flags`` lie within ±``half_h`` of each, itself included."""
    kernel = torch.ones(1, 1, 2 * half_h + 1, dtype=torch.float64)
    counts = torch.nn.functional.conv1d(flags.to(torch.float64)[:, None], kernel, padding=half_h)
    return counts[:, 0].round().to(torch.int64)


def exclude_hours(data: HourlyData, hours: Tensor) -> HourlyData:
    """``data`` with the (B, N) ``hours`` masked (never observed)."""
    if tuple(hours.shape) != tuple(data.mask.shape):
        raise LearningError(
            f"hours: expected shape {tuple(data.mask.shape)}, got {tuple(hours.shape)}"
        )
    if not bool(hours.any()):
        return data
    return HourlyData.create(
        t_in_c=data.t_in_c, t_out_c=data.t_out_c, q_sol_wm2=data.q_sol_wm2, u_kw=data.u_kw,
        mask=data.mask & ~hours, dtype=data.t_in_c.dtype,
    )  # fmt: skip
