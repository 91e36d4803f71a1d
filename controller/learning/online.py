r"""Hourly online update of θ_state with a held-out guard.

Each hour the service passes the sliding window of recent hourly data (B, N). The window
is split in time:

* **training part**: hours ``0 … N−H−1`` (every transition ending at or before the start
  of the held-out part);
* **held-out part**: the last H hours (``holdout_h``), i.e. the H transitions from hour
  N−H−1 onward, rolled out in one window from the observed temperature at its start.

Derivations and details: docs/learning.md, "Online updates of θ_state and their guard".
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from controller.defaults import ONLINE_STEPS
from controller.learning.data import HourlyData
from controller.learning.errors import LearningError
from controller.learning.state_loss import state_loss
from controller.learning.sysid import prior_penalty
from controller.model.params import BoundedParameterisation, ParamBounds, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel


@dataclass(frozen=True)
class OnlineConfig:
    """Options of :func:`online_update`.

    Attributes
    ----------
    steps:
        Adam steps per hour.
    lr:
        Adam learning rate in raw (logit) units.
    rollout_h:
        Rollout window (transitions) on the training part.
    holdout_h:
        Most recent hours held out from the steps and used by the guard.
    prior_weight:
        Weight of the raw-space pull toward the last accepted parameters.
    rel_tol, abs_tol_c2:
        Tolerated worsening of the held-out loss (relative; absolute in °C²).
    min_train_transitions:
        Fewer valid training transitions than this: no update (reason ``"too little data"``).
    recent_h:
        The newest hours of the held-out part, rolled out on their own: the candidate must
        not predict them worse either (0: no such check).
    """

    steps: int = ONLINE_STEPS
    lr: float = 0.01
    rollout_h: int = 24
    holdout_h: int = 24
    prior_weight: float = 1e-3
    rel_tol: float = 0.0
    abs_tol_c2: float = 1e-6
    min_train_transitions: int = 24
    recent_h: int = 6
    bounds: ParamBounds = field(default_factory=ParamBounds)
    dt_h: float = 1.0

    def __post_init__(self) -> None:
        checks = {
            "steps": self.steps >= 1,
            "lr": self.lr > 0,
            "rollout_h": self.rollout_h >= 1,
            "holdout_h": self.holdout_h >= 1,
            "prior_weight": self.prior_weight >= 0,
            "rel_tol": self.rel_tol >= 0,
            "abs_tol_c2": self.abs_tol_c2 >= 0,
            "min_train_transitions": self.min_train_transitions >= 1,
            "recent_h": 0 <= self.recent_h <= self.holdout_h,
        }
        for name, ok in checks.items():
            if not ok:
                raise LearningError(f"{name}: invalid value {getattr(self, name)!r}")


@dataclass(frozen=True)
class OnlineResult:
    """Outcome of one hourly update for B buildings.

    Attributes
    ----------
    accepted:
        (B,) bool.
    reasons:
        Per building, ``"accepted"`` or why the update was rejected.
    params:
        θ_state to use from now on: the candidate where accepted, the last accepted
        parameters elsewhere.
    candidate:
        θ_state the gradient steps produced (for diagnosis).
    loss_before, loss_after:
        (B,) held-out multi-step MSE of the last accepted parameters and of the candidate,
        °C² (NaN where there were no held-out transitions).
    """

    accepted: Tensor
    reasons: list[str]
    params: ThermalParams
    candidate: ThermalParams
    loss_before: Tensor
    loss_after: Tensor

    def per_building(self) -> list[dict[str, Any]]:
        """One JSON-ready dict per building: accepted, reason, params, loss_before/after."""
        rows = []
        for b, values in enumerate(self.params.to_dicts()):
            rows.append(
                {
                    "accepted": bool(self.accepted[b]),
                    "reason": self.reasons[b],
                    "params": values,
                    "loss_before": float(self.loss_before[b]),
                    "loss_after": float(self.loss_after[b]),
                }
            )
        return rows


def online_update(
    last: ThermalParams,
    window: HourlyData,
    config: OnlineConfig | None = None,
    *,
    cop: CopModel = DEFAULT_COP,
) -> OnlineResult:
    """Propose an update of θ_state from the recent window and accept it only if it helps.

    Parameters
    ----------
    last:
        The last accepted θ_state, fields (B,); must lie inside ``config.bounds``.
    window:
        The recent hourly data (B, N) with N > ``holdout_h`` + 1, oldest first.
    config:
        Options; defaults to :class:`OnlineConfig`.
    cop:
        Heat-pump COP model.

    Returns
    -------
    OnlineResult

    Raises
    ------
    LearningError
        If the window is too short for the held-out split or the batches differ.
    """
    cfg = config or OnlineConfig()
    if window.hours < cfg.holdout_h + 2:
        raise LearningError(
            f"window: {window.hours} hours cannot hold {cfg.holdout_h} held-out hours and a "
            "training part"
        )
    if last.batch_size != window.batch_size:
        raise LearningError(
            f"params: batch of {last.batch_size} does not match window's {window.batch_size}"
        )
    dtype = window.t_in_c.dtype
    last = last.to(dtype).detach()
    train = window.take_hours(None, window.hours - cfg.holdout_h)
    held = window.take_hours(window.hours - cfg.holdout_h - 1, None)
    param = BoundedParameterisation(cfg.bounds)

    def held_loss(p: ThermalParams) -> Tensor:
        return state_loss(p, held, cfg.holdout_h, dt_h=cfg.dt_h, cop=cop)

    recent = window.take_hours(window.hours - cfg.recent_h - 1, None) if cfg.recent_h else None

    def recent_loss(p: ThermalParams) -> Tensor:
        assert recent is not None
        return state_loss(p, recent, cfg.recent_h, dt_h=cfg.dt_h, cop=cop)

    with torch.no_grad():
        loss_before = held_loss(last)
    raw_last = param.to_raw(last).detach()
    raw = raw_last.clone().requires_grad_(True)
    opt = torch.optim.Adam([raw], lr=cfg.lr)
    n_train = train.valid_transitions().sum(1)
    has_train = n_train >= cfg.min_train_transitions
    for _ in range(cfg.steps):
        loss = state_loss(param.to_params(raw), train, cfg.rollout_h, dt_h=cfg.dt_h, cop=cop)
        total = loss + cfg.prior_weight * prior_penalty(raw, raw_last)
        # Buildings without enough data (NaN loss) take no step.
        total = torch.where(has_train & torch.isfinite(total), total, torch.zeros_like(total))
        opt.zero_grad()
        total.sum().backward()
        assert raw.grad is not None
        raw.grad = torch.nan_to_num(raw.grad, nan=0.0, posinf=0.0, neginf=0.0)
        opt.step()

    with torch.no_grad():
        candidate = param.to_params(raw.detach())
        loss_after = held_loss(candidate)
        values = candidate.stack()
        finite = torch.isfinite(values).all(1) & torch.isfinite(loss_after)
        inside = cfg.bounds.contains(candidate)
        has_held = held.valid_transitions().any(1)
        limit = loss_before * (1 + cfg.rel_tol) + cfg.abs_tol_c2
        # A last state that predicts nothing (non-finite) is beaten by any finite candidate.
        no_worse = (loss_after <= limit) | ~torch.isfinite(loss_before)
        recent_ok = torch.ones_like(no_worse)
        r0 = r1 = loss_before
        if recent is not None:
            # A transient anomaly (a window left open) inside the held-out day can make a
            # candidate bent toward it look better over the day; the newest hours, normal
            # again, show it is not. A lasting change shows in them too.
            r0, r1 = recent_loss(last), recent_loss(candidate)
            recent_ok = (r1 <= r0 * (1 + cfg.rel_tol) + cfg.abs_tol_c2) | ~torch.isfinite(r0)
        accepted = has_train & has_held & finite & inside & no_worse & recent_ok
        params = ThermalParams.from_tensor(torch.where(accepted[:, None], values, last.stack()))
    violations = cfg.bounds.violations(candidate)
    reasons = []
    for b in range(window.batch_size):
        if not bool(has_train[b]):
            reasons.append(
                f"too little data: {int(n_train[b])} valid training transitions "
                f"(need {cfg.min_train_transitions})"
            )
        elif not bool(has_held[b]):
            reasons.append("no held-out data: the most recent hours are all masked")
        elif not bool(finite[b]):
            reasons.append("non-finite parameters or held-out loss")
        elif not bool(inside[b]):
            reasons.append("out of bounds: " + "; ".join(violations[b]))
        elif not bool(no_worse[b]):
            reasons.append(
                f"held-out loss worse: {float(loss_before[b]):.4g} -> "
                f"{float(loss_after[b]):.4g} °C²"
            )
        elif not bool(recent_ok[b]):
            reasons.append(
                f"newest {cfg.recent_h} h predicted worse: {float(r0[b]):.4g} -> "
                f"{float(r1[b]):.4g} °C²"
            )
        else:
            reasons.append("accepted")
    return OnlineResult(
        accepted=accepted,
        reasons=reasons,
        params=params,
        candidate=candidate,
        loss_before=loss_before,
        loss_after=loss_after,
    )
