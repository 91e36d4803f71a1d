"""The agent's first fit and its recalibration (:mod:`controller.agent.hourly`, steps 1 and 3).

See :func:`initial_fit`: warm start, imitation (Eq. 6), initial calibration against the
Eq. 7 reward over several start states and forecast days of the history.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from controller.agent.config import AgentConfig, AgentError, AgentModel
from controller.learning import (
    CalibrationState,
    HourlyData,
    PlanningProblems,
    RewardWeights,
    cut_windows,
    fit_state_multistart,
    identifiability,
    imitate,
    initial_calibration,
    initial_cost_guess,
    state_loss,
)
from controller.learning.anomalies import anomalous_hours, exclude_hours
from controller.learning.defaults import hold_unexcited_at_defaults
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel


@dataclass(frozen=True)
class InitialFit:
    """Outcome of :func:`initial_fit`; the lists hold one JSON-ready entry per building.

    ``imitation_cost`` is θ_cost as imitation (Eq. 6) left it, before calibration: the
    start of online calibration and the cost of an imitation-only controller.
    """

    model: AgentModel
    losses: list[dict[str, Any]]
    identifiability: list[dict[str, Any]]
    summaries: list[str]
    imitation_cost: CostParams | None = None


def calibration_problems(
    data: HourlyData, target_c: Tensor, u_max_kw: Tensor, config: AgentConfig
) -> PlanningProblems:
    """Start states and forecast days for calibration: each building's most recent
    ``config.calibration_windows`` fully observed windows of the history.

    Parameters
    ----------
    data:
        (B, N) hourly history.
    target_c:
        (B, N) comfort target at the start of each hour, °C.
    u_max_kw:
        (B, 2) heat-pump and backup-heater limits, kW.
    config:
        The agent's options (windows, stride, horizon).

    Returns
    -------
    PlanningProblems
        The windows over all buildings.
    """
    win = cut_windows(data, target_c, config.horizon_h, config.calibration_stride_h)
    keep = torch.cat(
        [
            (win.building == b).nonzero()[-config.calibration_windows :, 0]
            for b in range(data.batch_size)
        ]
    )
    return PlanningProblems.from_windows(win, u_max_kw).select(keep)


def _best_calibration(
    params: ThermalParams,
    problems: PlanningProblems,
    weights: RewardWeights,
    starts: list[CostParams],
    config: AgentConfig,
    cop: CopModel,
) -> tuple[CostParams, Tensor, Tensor]:
    """Initial calibration from each start; per building the best. (θ_cost, reward of the
    first start's initial θ_cost, best reward), rewards (B,) in $."""
    runs = [
        initial_calibration(
            params, problems, weights, s, config.calibration, dt_h=config.dt_h, cop=cop
        )
        for s in starts
    ]
    best = torch.stack([r.reward_best for r in runs])  # (S, B)
    pick = best.argmax(0)
    costs = torch.stack([r.cost.stack() for r in runs])  # (S, B, 3)
    chosen = costs[pick, torch.arange(params.batch_size)]
    return CostParams(*chosen.unbind(1)), runs[0].reward_initial, best.amax(0)


class _StageClock:
    """Wall seconds of the consecutive stages of a fit (reported with its losses)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = round(now - self._last, 4)
        self._last = now


def warm_start(
    data: HourlyData,
    config: AgentConfig | None = None,
    *,
    init: ThermalParams | None = None,
    cop: CopModel = DEFAULT_COP,
) -> tuple[ThermalParams, HourlyData, Tensor]:
    """θ_state to start from, the history to learn from and its anomalous hours.

    The warm start is system identification on the history (or ``init``). COP anomalies
    (:mod:`controller.learning.anomalies`) bend it toward them, yet stand out against it:
    hours flagged under it are masked and, without ``init``, identification runs once more
    on the rest. Every later step learns from the masked history.

    Parameters
    ----------
    data:
        (B, N) hourly history.
    config:
        Options; defaults to :class:`AgentConfig`.
    init:
        Optional θ_state to start from instead of the identification.
    cop:
        COP model of the heat pump.

    Returns
    -------
    tuple
        θ_state (each field (B,)), the masked history (B, N) and the (B, N) bool anomalous
        hours.
    """
    cfg = config or AgentConfig()
    if init is None:
        start = fit_state_multistart(data, cfg.sysid, starts=cfg.sysid_starts, cop=cop).params
    else:
        start = init
    flagged = anomalous_hours(start, data, threshold=cfg.anomaly_threshold, dt_h=cfg.dt_h, cop=cop)
    if bool(flagged.any()):
        data = exclude_hours(data, flagged)
        if init is None:
            start = fit_state_multistart(data, cfg.sysid, starts=cfg.sysid_starts, cop=cop).params
    return start, data, flagged


def initial_fit(
    data: HourlyData,
    target_c: Tensor,
    u_max_kw: Tensor,
    weights: RewardWeights,
    config: AgentConfig | None = None,
    *,
    init: ThermalParams | None = None,
    init_cost: CostParams | None = None,
    cop: CopModel = DEFAULT_COP,
) -> InitialFit:
    """Warm start, imitation (Eq. 6) and initial calibration (Eq. 7) on the history.

    Parameters
    ----------
    data:
        Hourly history of B buildings under their existing controller, (B, N).
    target_c:
        (B, N) comfort target at the start of each hour, °C.
    u_max_kw:
        (B, 2) heat-pump and backup-heater limits, kW.
    weights:
        Eq. 7 prices shared by the batch.
    config:
        Options; defaults to :class:`AgentConfig`.
    init, init_cost:
        Optional starting θ_state (e.g. an operator's estimate; replaces the warm start)
        and θ_cost (default: :func:`initial_cost_guess`).
    cop:
        COP model of the heat pump.

    Returns
    -------
    InitialFit
        The published model (θ_state, θ_cost, calibration state, each (B,)) and its fit
        diagnostics.

    Raises
    ------
    AgentError
        When the fit leaves the physical bounds (only possible with an unconstrained
        parameterisation: such parameters are never returned).
    LearningError
        For unusable data (no fully observed window, bad shapes).
    """
    cfg = config or AgentConfig()
    u_max = torch.as_tensor(u_max_kw, dtype=data.t_in_c.dtype)
    window = cfg.imitation.window_h
    clock = _StageClock()
    start, data, flagged = warm_start(data, cfg, init=init, cop=cop)
    clock.lap("warm_start")
    with torch.no_grad():
        start_loss = state_loss(start, data, window, dt_h=cfg.dt_h, cop=cop)
    guess = initial_cost_guess(weights, u_max, cfg.horizon_h)
    imit = imitate(data, target_c, u_max, start, init_cost or guess, cfg.imitation, cop=cop)
    imit_loss = imit.loss_state[-1]
    clock.lap("imitation")
    # θ_state is for prediction: keep imitation's only where it predicts no worse.
    use_imitation = imit.within_bounds & (imit_loss <= start_loss)
    params = ThermalParams.from_tensor(
        torch.where(use_imitation[:, None], imit.params.stack(), start.stack())
    )
    inside = cfg.bounds.contains(params)
    if not bool(inside.all()):
        b = int((~inside).nonzero()[0, 0])
        raise AgentError(
            "fitted θ_state is physically impossible and was not published: "
            + "; ".join(cfg.bounds.violations(params)[b])
        )
    # A parameter the data cannot speak to (η with no backup use) is held at its
    # physical default, so the plan does not lean on an arbitrary value.
    params, _ = hold_unexcited_at_defaults(params, data, dt_h=cfg.dt_h)
    problems = calibration_problems(data, target_c, u_max, cfg)
    cost, reward_before, reward_after = _best_calibration(
        params, problems, weights, [imit.cost, guess], cfg, cop
    )
    clock.lap("calibration")
    with torch.no_grad():
        final_loss = state_loss(params, data, window, dt_h=cfg.dt_h, cop=cop)
        one_step = state_loss(params, data, 1, dt_h=cfg.dt_h, cop=cop)
    ident = identifiability(
        params, data, window_h=window, bounds=cfg.bounds, dt_h=cfg.dt_h, cop=cop
    )
    clock.lap("identifiability")
    losses = [
        {
            "state_multi_step_c2": float(final_loss[b]),
            "state_one_step_c2": float(one_step[b]),
            "warm_start_state_c2": float(start_loss[b]),
            "imitation_state_c2": float(imit_loss[b]),
            "imitation_action_kw2": float(imit.loss_action[-1, b]),
            "imitation_lam": cfg.imitation.lam,
            "theta_state_from": "imitation" if bool(use_imitation[b]) else "warm start",
            "calibration_reward_before_usd": float(reward_before[b]),
            "calibration_reward_after_usd": float(reward_after[b]),
            "calibration_problems": int((problems.building == b).sum()),
            "hours": int(data.mask[b].sum()),
            "anomalous_hours": int(flagged[b].sum()),
            "seconds": dict(clock.seconds),
        }
        for b in range(data.batch_size)
    ]
    summaries = [ident.summary(b) for b in range(data.batch_size)]
    model = AgentModel(params=params, calibration=CalibrationState.start(cost))
    return InitialFit(model, losses, ident.to_json(), summaries, imitation_cost=imit.cost)


def recalibrate(
    model: AgentModel,
    data: HourlyData,
    target_c: Tensor,
    u_max_kw: Tensor,
    weights: RewardWeights,
    config: AgentConfig | None = None,
    *,
    cop: CopModel = DEFAULT_COP,
) -> tuple[AgentModel, dict[str, float]]:
    """Initial calibration of θ_cost anew (``initial`` mode, after a price change), from the
    current θ_cost and from :func:`initial_cost_guess`; θ_state unchanged.

    Parameters
    ----------
    model:
        The agent's current model of B buildings.
    data:
        (B, N) hourly history to plan over.
    target_c:
        (B, N) comfort target at the start of each hour, °C.
    u_max_kw:
        (B, 2) heat-pump and backup-heater limits, kW.
    weights:
        Eq. 7 prices shared by the batch.
    config:
        Options; defaults to :class:`AgentConfig`.
    cop:
        COP model of the heat pump.

    Returns
    -------
    tuple
        The model with the new θ_cost, and an info dict that for B = 1 holds the rewards
        before and after ($).
    """
    cfg = config or AgentConfig()
    u_max = torch.as_tensor(u_max_kw, dtype=data.t_in_c.dtype)
    problems = calibration_problems(data, target_c, u_max, cfg)
    guess = initial_cost_guess(weights, u_max, cfg.horizon_h)
    cost, before, after = _best_calibration(
        model.params, problems, weights, [model.cost, guess], cfg, cop
    )
    info = {"reward_before_usd": float(before[0]), "reward_after_usd": float(after[0])}
    return AgentModel(model.params, CalibrationState.start(cost)), info
