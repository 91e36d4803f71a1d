r"""Imitation learning (Eq. 6): fit θ_state and θ_cost jointly to an existing controller.

Derivations and details: docs/learning.md, "Imitation learning (Eq. 6)".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.learning.errors import LearningError
from controller.learning.state_loss import state_loss
from controller.learning.sysid import broadcast_params
from controller.learning.windows import Windows, cut_windows, per_building_mean
from controller.model.params import CostParams, ParamBounds, ThermalParams, parameterisation
from controller.model.thermal import DEFAULT_COP, CopModel
from controller.mpc import MpcConvergenceError, mpc_plan


@dataclass(frozen=True)
class ImitationConfig:
    """Options of :func:`imitate`.

    Attributes
    ----------
    lr:
        Adam learning rate (raw units of θ_state; log units of θ_cost).
    lam:
        λ of Eq. 6, weight of the action loss (°C²/kW²).
    epochs:
        Full-batch Adam steps.
    window_h, stride_h:
        Length and spacing of the planning windows (hours).
    kind:
        θ_state parameterisation: ``"bounded"`` (default) or ``"unconstrained"``.
    fit_state:
        False keeps θ_state fixed (e.g. after a system identification) and learns θ_cost.
    """

    lr: float = 0.05
    lam: float = 1.0
    epochs: int = 50
    window_h: int = 24
    stride_h: int = 24
    kind: Literal["bounded", "unconstrained"] = "bounded"
    fit_state: bool = True
    bounds: ParamBounds = field(default_factory=ParamBounds)
    dt_h: float = 1.0

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise LearningError(f"lr: must be positive, got {self.lr}")
        if not self.lam >= 0:
            raise LearningError(f"lam: must be ≥ 0, got {self.lam}")
        if self.epochs < 0:
            raise LearningError(f"epochs: must be ≥ 0, got {self.epochs}")
        if self.kind not in ("bounded", "unconstrained"):
            raise LearningError(f"param: unknown parameterisation {self.kind!r}")


@dataclass(frozen=True)
class ImitationResult:
    """Fitted parameters and (epochs + 1, B) loss histories (before each step, at the end).

    Attributes
    ----------
    params, cost:
        θ_state and θ_cost after the last step, fields (B,).
    loss_state, loss_action, loss_total:
        Histories in °C², kW² and °C² + λ·kW².
    windows:
        (B,) number of planning windows per building.
    within_bounds, violations:
        Physical plausibility of ``params`` (relevant for the unconstrained kind).
    """

    params: ThermalParams
    cost: CostParams
    loss_state: Tensor
    loss_action: Tensor
    loss_total: Tensor
    windows: Tensor
    within_bounds: Tensor
    violations: list[list[str]]


def imitate(
    data: HourlyData,
    x_target_c: Tensor,
    u_max_kw: Tensor,
    init: ThermalParams,
    init_cost: CostParams,
    config: ImitationConfig | None = None,
    *,
    cop: CopModel = DEFAULT_COP,
    on_epoch: Callable[[int, Tensor, Tensor], None] | None = None,
) -> ImitationResult:
    """Fit θ_state and θ_cost by Adam on Eq. 6.

    Parameters
    ----------
    data:
        Hourly history (B, N) recorded under the existing controller.
    x_target_c:
        (B, N) comfort target for the temperature at the start of each hour, °C.
    u_max_kw:
        (B, 2) or (2,) maximum heat-pump and backup-heater power, kW (minimum 0).
    init, init_cost:
        Starting θ_state and θ_cost, fields (B,) or (1,).
    config:
        Options; defaults to :class:`ImitationConfig`.
    cop:
        Heat-pump COP model.
    on_epoch:
        Called after each evaluation as ``on_epoch(epoch, loss_state (B,), loss_action
        (B,))`` (epoch 0 is the start), e.g. to drive a progress bar.

    Returns
    -------
    ImitationResult

    Raises
    ------
    LearningError
        For bad shapes, observed powers outside the box, no usable window or an MPC that
        fails to converge.
    """
    cfg = config or ImitationConfig()
    B = data.batch_size
    dtype = data.t_in_c.dtype
    u_max = torch.as_tensor(u_max_kw, dtype=dtype)
    u_max = u_max.expand(B, 2).clone() if u_max.shape == (2,) else u_max
    if tuple(u_max.shape) != (B, 2) or not bool((u_max > 0).all()):
        raise LearningError(f"u_max_kw: need positive (B, 2) maxima, got {tuple(u_max.shape)}")
    over = data.mask[..., None] & (data.u_kw > u_max[:, None, :] * (1 + 1e-6) + 1e-9)
    if bool(over.any()):
        b, k, j = (int(i) for i in over.nonzero()[0])
        name = ("p_hp_kw", "p_bh_kw")[j]
        raise LearningError(
            f"{name}: {float(data.u_kw[b, k, j]):.4g} kW at hour {k} exceeds the maximum "
            f"{float(u_max[b, j]):.4g} kW"
        )
    win = cut_windows(data, x_target_c, cfg.window_h, cfg.stride_h)
    param = parameterisation(cfg.kind, cfg.bounds)
    init = broadcast_params(init, B, "init").to(dtype)
    if init_cost.batch_size not in (1, B):
        raise LearningError(f"init_cost: batch of {init_cost.batch_size} does not match {B}")
    raw_state = param.to_raw(init).detach().clone().requires_grad_(cfg.fit_state)
    raw_cost = init_cost.to_raw().to(dtype).expand(B, 3).clone().requires_grad_(True)
    leaves = [raw_cost] + ([raw_state] if cfg.fit_state else [])
    opt = torch.optim.Adam(leaves, lr=cfg.lr)
    lo = torch.zeros(win.count, 2, dtype=dtype)
    hi = u_max[win.building]

    hist_s, hist_a = [], []
    for epoch in range(cfg.epochs + 1):
        params = param.to_params(raw_state)
        cost = CostParams.from_raw(raw_cost)
        l_state = state_loss(params, data, cfg.window_h, dt_h=cfg.dt_h, cop=cop)
        l_action = _action_loss(params, cost, win, lo, hi, B, cfg.dt_h, cop)
        hist_s.append(l_state.detach())
        hist_a.append(l_action.detach())
        if on_epoch is not None:
            on_epoch(epoch, hist_s[-1], hist_a[-1])
        if epoch == cfg.epochs:
            break
        opt.zero_grad()
        (l_state + cfg.lam * l_action).sum().backward()
        opt.step()

    params = param.to_params(raw_state.detach())
    loss_state, loss_action = torch.stack(hist_s), torch.stack(hist_a)
    return ImitationResult(
        params=params,
        cost=CostParams.from_raw(raw_cost.detach()),
        loss_state=loss_state,
        loss_action=loss_action,
        loss_total=loss_state + cfg.lam * loss_action,
        windows=torch.zeros(B, dtype=torch.int64).index_add(
            0, win.building, torch.ones_like(win.building)
        ),
        within_bounds=cfg.bounds.contains(params),
        violations=cfg.bounds.violations(params),
    )


def _action_loss(
    params: ThermalParams,
    cost: CostParams,
    win: Windows,
    lo: Tensor,
    hi: Tensor,
    batch: int,
    dt_h: float,
    cop: CopModel,
) -> Tensor:
    """(B,) mean squared planned-minus-observed action over each building's windows."""
    try:
        plan = mpc_plan(
            params.select(win.building),
            cost.select(win.building),
            win.x0_c,
            win.t_out_c,
            win.q_sol_wm2,
            win.x_target_c,
            lo,
            hi,
            dt_h,
            cop=cop,
        )
    except (MpcConvergenceError, ValueError) as exc:
        raise LearningError(f"mpc: planning a training window failed: {exc}") from exc
    per_window = ((plan.u - win.u_obs_kw) ** 2).sum(-1).mean(-1)  # (P,)
    return per_building_mean(per_window, win.building, batch)
