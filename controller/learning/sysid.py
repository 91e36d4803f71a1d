r"""Offline system identification: fit θ_state by minimising the multi-step
:math:`\mathcal{L}_{state}` with Adam.

Derivations and details: docs/learning.md, "System identification".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor

from controller.learning.data import HourlyData
from controller.learning.errors import LearningError
from controller.learning.jacobian import batched_jacobian
from controller.learning.state_loss import Prediction, predict, state_loss
from controller.model.params import (
    BoundedParameterisation,
    ParamBounds,
    Parameterisation,
    ThermalParams,
    parameterisation,
)
from controller.model.thermal import DEFAULT_COP, CopModel


@dataclass(frozen=True)
class SysIdConfig:
    """Options of :func:`fit_state`.

    Attributes
    ----------
    lr:
        Adam learning rate in raw space (logit units for the bounded parameterisation,
        physical units for the unconstrained one).
    epochs:
        Number of full-batch Adam steps.
    window_h:
        Rollout window in transitions (24 h: the MPC's horizon); 1 gives one-step fitting.
    kind:
        ``"bounded"`` (default) or ``"unconstrained"`` (the paper's; for diagnosis only).
    prior_weight:
        Weight of the quadratic raw-space pull toward the reference (0 disables it).
    optimizer:
        ``"adam"`` (the paper's; ``epochs`` steps) or ``"lm"`` (Levenberg–Marquardt;
        ``epochs`` iterations, a few tens suffice).
    bounds:
        Physical bounds: the box of the bounded parameterisation and the plausibility check.
    dt_h:
        Step length of the data, hours.
    """

    lr: float = 0.05
    epochs: int = 300
    window_h: int = 24
    kind: Literal["bounded", "unconstrained"] = "bounded"
    prior_weight: float = 0.0
    optimizer: Literal["adam", "lm"] = "adam"
    bounds: ParamBounds = field(default_factory=ParamBounds)
    dt_h: float = 1.0

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise LearningError(f"lr: must be positive, got {self.lr}")
        if self.epochs < 0:
            raise LearningError(f"epochs: must be ≥ 0, got {self.epochs}")
        if self.window_h < 1:
            raise LearningError(f"window_h: must be ≥ 1, got {self.window_h}")
        if self.prior_weight < 0:
            raise LearningError(f"prior_weight: must be ≥ 0, got {self.prior_weight}")
        if self.kind not in ("bounded", "unconstrained"):
            raise LearningError(f"param: unknown parameterisation {self.kind!r}")
        if self.optimizer not in ("adam", "lm"):
            raise LearningError(f"optimizer: unknown optimiser {self.optimizer!r}")


@dataclass(frozen=True)
class SysIdResult:
    """Outcome of :func:`fit_state` for B buildings.

    Attributes
    ----------
    params:
        θ_state with the lowest objective seen, fields (B,).
    loss_history:
        (epochs + 1, B) multi-step :math:`\\mathcal{L}_{state}` (°C²) before each step and
        at the end.
    loss_multi_step, loss_one_step:
        (B,) final multi-step (``window_h``) and one-step MSE of ``params``, °C².
    within_bounds:
        (B,) bool, every parameter finite and inside ``bounds`` (always true when bounded).
    violations:
        Per building, the parameters outside their bounds, in words.
    """

    params: ThermalParams
    loss_history: Tensor
    loss_multi_step: Tensor
    loss_one_step: Tensor
    within_bounds: Tensor
    violations: list[list[str]]


def prior_penalty(raw: Tensor, raw_ref: Tensor) -> Tensor:
    """(B,) mean squared raw-space distance ``mean_j (r_j − r_ref,j)²``."""
    return ((raw - raw_ref) ** 2).mean(1)


def fit_state(
    data: HourlyData,
    init: ThermalParams,
    config: SysIdConfig | None = None,
    *,
    reference: ThermalParams | None = None,
    cop: CopModel = DEFAULT_COP,
) -> SysIdResult:
    """Fit θ_state to hourly data by Adam on the multi-step state loss.

    Parameters
    ----------
    data:
        Hourly series for B buildings (see :class:`~controller.learning.data.HourlyData`).
    init:
        Starting θ_state, fields (B,) (or (1,), broadcast). Under the bounded
        parameterisation a start on or outside a bound is moved just inside it.
    config:
        Optimiser and loss options; defaults to :class:`SysIdConfig`.
    reference:
        Centre of the optional prior (defaults to ``init``); used when
        ``config.prior_weight > 0``.
    cop:
        Heat-pump COP model.

    Returns
    -------
    SysIdResult

    Raises
    ------
    LearningError
        For mismatched batches or a building with no valid transition.
    """
    cfg = config or SysIdConfig()
    param: Parameterisation = parameterisation(cfg.kind, cfg.bounds)
    init = broadcast_params(init, data.batch_size, "init")
    reference = broadcast_params(reference or init, data.batch_size, "reference")
    counts = data.valid_transitions().sum(1)
    if bool((counts == 0).any()):
        b = int((counts == 0).nonzero()[0, 0])
        raise LearningError(f"data: building {b} has no valid hour-to-hour transition")

    dtype = data.t_in_c.dtype
    raw_ref = param.to_raw(reference.to(dtype)).detach()
    raw0 = param.to_raw(init.to(dtype)).detach()
    fit = _fit_lm if cfg.optimizer == "lm" else _fit_adam
    best_raw, history = fit(
        raw0,
        lambda r: predict(param.to_params(r), data, cfg.window_h, dt_h=cfg.dt_h, cop=cop),
        raw_ref,
        cfg,
    )

    with torch.no_grad():
        params = param.to_params(best_raw)
        multi = state_loss(params, data, cfg.window_h, dt_h=cfg.dt_h, cop=cop)
        one = state_loss(params, data, 1, dt_h=cfg.dt_h, cop=cop)
    return SysIdResult(
        params=params,
        loss_history=history,
        loss_multi_step=multi,
        loss_one_step=one,
        within_bounds=cfg.bounds.contains(params),
        violations=cfg.bounds.violations(params),
    )


def broadcast_params(params: ThermalParams, batch: int, name: str) -> ThermalParams:
    """``params`` for ``batch`` buildings: unchanged, or a batch of one repeated.

    Raises
    ------
    LearningError
        Naming ``name`` when the batch sizes cannot be matched.
    """
    if params.batch_size == batch:
        return params
    if params.batch_size == 1:
        return ThermalParams.from_tensor(params.stack().expand(batch, -1).clone())
    raise LearningError(f"{name}: batch of {params.batch_size} does not match data's {batch}")


Predictor = Callable[[Tensor], Prediction]


def _fit_adam(
    raw0: Tensor, predictor: Predictor, raw_ref: Tensor, cfg: SysIdConfig
) -> tuple[Tensor, Tensor]:
    """Adam on the summed objective; returns the best raw point and the loss history."""
    raw = raw0.clone().requires_grad_(True)
    opt = torch.optim.Adam([raw], lr=cfg.lr)
    history = []
    best_raw = raw0.clone()
    best_total = torch.full(raw0.shape[:1], float("inf"), dtype=raw0.dtype)
    for epoch in range(cfg.epochs + 1):
        loss = predictor(raw).mse()
        total = loss + cfg.prior_weight * prior_penalty(raw, raw_ref)
        history.append(loss.detach())
        finite = torch.isfinite(total)
        better = finite & (total.detach() < best_total)
        best_total = torch.where(better, total.detach(), best_total)
        best_raw = torch.where(better[:, None], raw.detach(), best_raw)
        if epoch == cfg.epochs:
            break
        opt.zero_grad()
        # A building whose loss blew up must not poison the others' gradients.
        torch.where(finite, total, torch.zeros_like(total)).sum().backward()
        assert raw.grad is not None
        raw.grad = torch.nan_to_num(raw.grad, nan=0.0, posinf=0.0, neginf=0.0)
        opt.step()
    return best_raw, torch.stack(history)


def _fit_lm(
    raw0: Tensor, predictor: Predictor, raw_ref: Tensor, cfg: SysIdConfig
) -> tuple[Tensor, Tensor]:
    """Per-building Levenberg–Marquardt; returns the final raw point and loss history."""
    prior_scale = (cfg.prior_weight / raw0.shape[1]) ** 0.5

    def residuals(r: Tensor) -> Tensor:
        pred = predictor(r)
        count = pred.valid.sum(1, keepdim=True).to(r.dtype)
        return torch.cat([pred.residual_c / count.sqrt(), prior_scale * (r - raw_ref)], dim=1)

    raw = raw0.clone()
    res, jac = batched_jacobian(residuals, raw)
    cost = (res**2).sum(1)
    damping = torch.full_like(cost, 1e-3)
    n_res = res.shape[1] - raw.shape[1]
    history = [(res[:, :n_res] ** 2).sum(1)]
    for _ in range(cfg.epochs):
        grad = (jac * res[..., None]).sum(1)  # (B, P)
        hess = jac.transpose(1, 2) @ jac  # (B, P, P)
        diag = torch.diagonal(hess, dim1=1, dim2=2).clamp_min(1e-12)
        # The tiny ridge keeps the solve defined where the data do not inform a parameter.
        ridge = 1e-12 * diag.amax(1, keepdim=True)
        lhs = hess + torch.diag_embed(damping[:, None] * diag + ridge)
        step = -torch.linalg.solve(lhs, grad)
        trial = raw + step
        if cfg.kind == "bounded":
            # σ(±30) is within 1e-13 of a bound: further out the parameter cannot move, and
            # an unbounded raw value would only wreck the conditioning of later steps.
            trial = trial.clamp(-30.0, 30.0)
        with torch.no_grad():
            trial_cost = (residuals(trial) ** 2).sum(1)
        better = torch.isfinite(trial_cost) & (trial_cost < cost)
        # Converged: the accepted step no longer lowers the cost measurably, or the
        # damping has grown so large that no step is being taken (1e-20 °C²: exact fit).
        stalled = (better & (cost - trial_cost <= 1e-12 * cost + 1e-20)) | (damping >= 1e10)
        raw = torch.where(better[:, None], trial, raw)
        damping = torch.where(better, damping / 3.0, damping * 4.0).clamp(1e-12, 1e12)
        res, jac = batched_jacobian(residuals, raw)
        cost = (res**2).sum(1)
        history.append((res[:, :n_res] ** 2).sum(1))
        if bool(stalled.all()):
            break
    return raw, torch.stack(history)


def fit_state_multistart(
    data: HourlyData,
    config: SysIdConfig | None = None,
    *,
    starts: int = 4,
    seed: int = 0,
    cop: CopModel = DEFAULT_COP,
) -> SysIdResult:
    """:func:`fit_state` from several spread-out starts per building; keep the best.

    The thermal model has local minima (the paper's Section 3.1), so a single start can
    settle in a poor one. The starts are the centre of the bounded box (raw 0) and
    ``starts − 1`` scrambled Sobol points in raw [−2, 2]^6, all inside the bounds; the
    B·K fits run as one batch and, per building, the lowest multi-step loss wins.

    Parameters
    ----------
    data:
        Hourly series for B buildings.
    config:
        As for :func:`fit_state` (``prior_weight`` pulls toward each run's own start).
    starts:
        K ≥ 1 starting points per building.
    seed:
        Seed of the Sobol scrambling, so the result is reproducible.
    cop:
        COP model of the heat pump.
    """
    cfg = config or SysIdConfig()
    if starts < 1:
        raise LearningError(f"starts: must be ≥ 1, got {starts}")
    dtype = data.t_in_c.dtype
    raw = torch.zeros(starts, 6, dtype=dtype)
    if starts > 1:
        sobol = torch.quasirandom.SobolEngine(6, scramble=True, seed=seed)
        raw[1:] = 4.0 * sobol.draw(starts - 1, dtype=dtype) - 2.0
    B = data.batch_size
    start_params = BoundedParameterisation(cfg.bounds).to_params(raw.repeat(B, 1))  # (B·K,)
    rows = torch.arange(B).repeat_interleave(starts)
    fits = fit_state(data.select(rows), start_params, cfg, cop=cop)
    score = torch.nan_to_num(fits.loss_multi_step, nan=float("inf")).reshape(B, starts)
    best = score.argmin(1) + starts * torch.arange(B)
    return SysIdResult(
        params=fits.params.select(best),
        loss_history=fits.loss_history[:, best],
        loss_multi_step=fits.loss_multi_step[best],
        loss_one_step=fits.loss_one_step[best],
        within_bounds=fits.within_bounds[best],
        violations=[fits.violations[int(i)] for i in best],
    )
