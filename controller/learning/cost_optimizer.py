"""Persistent, JSON-serialisable Adam state on r = log θ_cost, and its projected ascent step.

The service stores the state between hours (:meth:`CalibrationState.to_json`), so online
calibration continues where it left off after a restart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from controller.learning.errors import LearningError
from controller.model.params import COST_NAMES, CostParams

# log θ_cost is kept within e^±25 (1e-11 … 7e10): far beyond any sensible weight, close
# enough that the MPC's QP stays well conditioned.
_RAW_LIMIT = 25.0


@dataclass(frozen=True)
class CalibrationState:
    """Adam state on r = log θ_cost for B buildings, persisted between hours.

    Attributes
    ----------
    raw:
        (B, 3) log θ_cost in :data:`~controller.model.params.COST_NAMES` order.
    m, v:
        (B, 3) first and second moment estimates of the reward gradient.
    step:
        (B,) int64 number of steps taken.
    """

    raw: Tensor
    m: Tensor
    v: Tensor
    step: Tensor

    @classmethod
    def start(cls, cost: CostParams) -> CalibrationState:
        """A fresh state at ``cost`` (zero moments)."""
        raw = cost.to_raw().detach().to(torch.float64)
        zeros = torch.zeros_like(raw)
        return cls(
            raw=raw, m=zeros, v=zeros.clone(), step=torch.zeros(raw.shape[0], dtype=torch.int64)
        )

    @property
    def cost(self) -> CostParams:
        """θ_cost = exp(raw), positive by construction."""
        return CostParams.from_raw(self.raw)

    def to_json(self) -> list[dict[str, Any]]:
        """Per building ``{"raw": {O, R1, R2}, "m": [...], "v": [...], "step": int}``."""
        rows = []
        for b in range(self.raw.shape[0]):
            rows.append(
                {
                    "raw": dict(zip(COST_NAMES, self.raw[b].tolist(), strict=True)),
                    "m": self.m[b].tolist(),
                    "v": self.v[b].tolist(),
                    "step": int(self.step[b]),
                }
            )
        return rows

    @classmethod
    def from_json(cls, rows: list[dict[str, Any]]) -> CalibrationState:
        """Inverse of :meth:`to_json`.

        Raises
        ------
        LearningError
            For a missing or malformed field.
        """
        try:
            raw = torch.tensor(
                [[float(r["raw"][n]) for n in COST_NAMES] for r in rows], dtype=torch.float64
            )
            m = torch.tensor([[float(x) for x in r["m"]] for r in rows], dtype=torch.float64)
            v = torch.tensor([[float(x) for x in r["v"]] for r in rows], dtype=torch.float64)
            step = torch.tensor([int(r["step"]) for r in rows], dtype=torch.int64)
        except (KeyError, TypeError, ValueError) as exc:
            raise LearningError(f"calibration_state: malformed ({exc})") from exc
        if m.shape != raw.shape or v.shape != raw.shape or bool((v < 0).any()):
            raise LearningError("calibration_state: m and v must be 3 values each, v ≥ 0")
        if not bool(torch.isfinite(raw).all() & torch.isfinite(m).all() & torch.isfinite(v).all()):
            raise LearningError("calibration_state: non-finite values")
        return cls(raw=raw, m=m, v=v, step=step)


@dataclass(frozen=True)
class AdamSettings:
    """Adam hyper-parameters of the calibration (lr in log units of θ_cost)."""

    lr: float = 0.05
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-12

    def __post_init__(self) -> None:
        if not self.lr > 0 or not 0 <= self.beta1 < 1 or not 0 <= self.beta2 < 1:
            raise LearningError(f"lr: need lr > 0 and betas in [0, 1), got {self}")


def adam_ascent(
    state: CalibrationState,
    grad: Tensor,
    settings: AdamSettings,
    lr: Tensor | float | None = None,
    active: Tensor | None = None,
) -> CalibrationState:
    """One projected Adam *ascent* step on r = log θ_cost; see the module docstring.

    Parameters
    ----------
    state:
        The calibration state of B buildings.
    grad:
        (B, 3) ∂reward/∂r.
    settings:
        The Adam options.
    lr:
        Overrides ``settings.lr`` (float or (B,)).
    active:
        (B,) bool: the buildings that step (the others keep their state).

    Returns
    -------
    CalibrationState
        The state after the step.
    """
    grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
    act = torch.ones(grad.shape[0], dtype=torch.bool) if active is None else active
    rate = torch.as_tensor(settings.lr if lr is None else lr, dtype=grad.dtype)
    rate = rate.expand(grad.shape[0])[:, None] if rate.ndim else rate
    step = state.step + act.to(torch.int64)
    m = settings.beta1 * state.m + (1 - settings.beta1) * grad
    v = settings.beta2 * state.v + (1 - settings.beta2) * grad**2
    t = step.clamp_min(1).to(grad.dtype)[:, None]
    m_hat = m / (1 - settings.beta1**t)
    v_hat = v / (1 - settings.beta2**t)
    direction = m_hat / (v_hat.sqrt() + settings.eps)
    direction = direction - direction.mean(1, keepdim=True)  # keep the common scale fixed
    raw = (state.raw + rate * direction).clamp(-_RAW_LIMIT, _RAW_LIMIT)
    keep = act[:, None]
    return CalibrationState(
        raw=torch.where(keep, raw, state.raw),
        m=torch.where(keep, m, state.m),
        v=torch.where(keep, v, state.v),
        step=step,
    )
