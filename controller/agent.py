r"""The hourly learn-and-plan agent of bldgctl, without any I/O, batched over buildings.

The service's hourly cycle and the simulator's learned controllers call exactly these
functions; they differ only in where the data come from and where the results go.

Per building and hour the agent

1. fits a first model once enough history exists (:func:`initial_fit`): a system
   identification warm start (or a given θ_state), imitation of the existing controller
   (Eq. 6), then initial calibration of θ_cost against the Eq. 7 reward over several
   start states and forecast days of the history. Imitation may bend θ_state toward
   whatever makes the MPC mimic a reactive controller (the paper's finding), so its
   θ_state is kept only if it predicts the history no worse than the warm start;
   either way θ_state lies inside the physical bounds or nothing is returned;
2. updates θ_state online from the newest hours, accepted only by the held-out guard of
   :func:`~controller.learning.online_update` (:func:`update_state`);
3. calibrates θ_cost: one gradient-ascent step on Eq. 7 per hour (``online`` mode,
   :func:`calibrate_online`) or a full recalibration when the prices change
   (``initial`` mode, :func:`recalibrate`);
4. plans the next 24 hours with the box-constrained MPC of Eq. 2 (:func:`plan`).

Consecutive rejections. The guard rejects every candidate that does not predict the
newest day better than the parameters in use, which happens in most hours once the model
has converged; that alone is no reason to stop planning. :func:`update_state` therefore
counts only rejections made while the parameters in use predict the held-out day badly
(24-hour rollout MSE above ``rejection_max_mse_c2``): the model no longer describes the
house and learning cannot repair it. ``max_rejections`` of those in a row ask for the
fallback. With ``rejection_max_mse_c2 = 0`` every rejection counts.

This module is the entry point; the options and the model live in
:mod:`controller.agent_base`, the first fit and recalibration in
:mod:`controller.agent_fit`, and all of them are importable from here.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from controller.agent_base import AgentConfig, AgentError, AgentModel
from controller.agent_fit import InitialFit, calibration_problems, initial_fit, recalibrate
from controller.learning import (
    CalibrationState,
    HourlyData,
    LearningError,
    OnlineResult,
    PlanningProblems,
    RewardWeights,
    online_calibration_step,
    online_update,
)
from controller.model import DEFAULT_COP, CopModel
from controller.mpc import MpcConvergenceError, mpc_plan
from controller.params import ThermalParams
from controller.resample import HourlySeries


def data_from_series(series: HourlySeries) -> HourlyData:
    """Learning data (a batch of one) from resampled hourly telemetry.

    Missing hours and hours with a defrost cycle are not observed, so they never enter a
    loss (see :meth:`HourlyData.from_hourly_means` for the boundary estimate of T_in).
    """
    return HourlyData.from_hourly_means(
        t_in_mean_c=series.channel("t_in_c"),
        t_out_c=series.channel("t_out_c"),
        q_sol_wm2=series.channel("q_sol_wm2"),
        p_hp_kw=series.channel("p_hp_kw"),
        p_bh_kw=series.channel("p_bh_kw"),
        observed=~series.missing & ~series.defrost,
    )


@dataclass(frozen=True)
class StateUpdate:
    """Outcome of :func:`update_state` for B buildings.

    ``rejections`` (B,) is the run of consecutive guard rejections made while the
    parameters in use predicted the held-out day badly (every rejection when
    ``rejection_max_mse_c2`` is 0); an acceptance or a rejection of a candidate while the
    model is fine ends the run, a skipped update (too little data) leaves it as it is.
    ``fallback`` (B,) bool: the run has reached ``max_rejections``.
    """

    result: OnlineResult
    skipped: Tensor
    rejections: Tensor
    fallback: Tensor

    @property
    def params(self) -> ThermalParams:
        return self.result.params


def update_state(
    last: ThermalParams,
    window: HourlyData,
    rejections: Tensor,
    config: AgentConfig | None = None,
    *,
    cop: CopModel = DEFAULT_COP,
) -> StateUpdate:
    """One guarded online θ_state update on the recent ``window`` (B, N).

    ``rejections`` (B,) int is the run of counted rejections before this hour (see
    :class:`StateUpdate`).
    """
    cfg = config or AgentConfig()
    oc = cfg.online
    result = online_update(last, window, oc, cop=cop)
    train = window.take_hours(None, window.hours - oc.holdout_h)
    held = window.take_hours(window.hours - oc.holdout_h - 1, None)
    skipped = (train.valid_transitions().sum(1) < oc.min_train_transitions) | ~(
        held.valid_transitions().any(1)
    )
    rejected = ~result.accepted & ~skipped
    # NaN (nothing predicted) counts as degraded.
    degraded = ~(result.loss_before <= cfg.rejection_max_mse_c2) | (cfg.rejection_max_mse_c2 == 0)
    counted = rejected & degraded
    reset = result.accepted | (rejected & ~degraded)
    count = torch.where(reset, 0, rejections + counted.to(rejections.dtype))
    fallback = count >= cfg.max_rejections
    return StateUpdate(result, skipped, count, fallback)


def hour_problem(
    x0_c: Tensor, t_out_c: Tensor, q_sol_wm2: Tensor, x_target_c: Tensor, u_max_kw: Tensor
) -> PlanningProblems:
    """This hour's planning problem per building: x0 (B,), forecast and target (B, T)
    (target for the temperature at the end of each step), limits (B, 2)."""
    B = int(x0_c.shape[0])
    return PlanningProblems(
        building=torch.arange(B),
        x0_c=x0_c,
        t_out_c=t_out_c,
        q_sol_wm2=q_sol_wm2,
        x_target_c=x_target_c,
        u_min_kw=torch.zeros_like(u_max_kw),
        u_max_kw=u_max_kw,
    )


def calibrate_online(
    model: AgentModel,
    problem: PlanningProblems,
    weights: RewardWeights,
    config: AgentConfig | None = None,
    *,
    cop: CopModel = DEFAULT_COP,
) -> tuple[AgentModel, Tensor]:
    """One Adam ascent step of log θ_cost on this hour's Eq. 7 reward (``online`` mode).

    Returns the model with the new θ_cost and the (B,) reward of the plan before the step.
    """
    cfg = config or AgentConfig()
    step = online_calibration_step(
        model.calibration, model.params, problem, weights, settings=cfg.calibration_adam,
        dt_h=cfg.dt_h, cop=cop,
    )  # fmt: skip
    return AgentModel(model.params, step.state), step.reward_before


@dataclass(frozen=True)
class HourPlan:
    """A 24-hour plan: x (B, T) °C at the end of each step, u (B, T, 2) kW."""

    x_c: Tensor
    u_kw: Tensor
    iterations: int


def plan(
    model: AgentModel,
    problem: PlanningProblems,
    config: AgentConfig | None = None,
    *,
    u_init: Tensor | None = None,
    cop: CopModel = DEFAULT_COP,
) -> HourPlan:
    """Solve the MPC (Eq. 2) for this hour's problem, warm-started from ``u_init``.

    Raises
    ------
    AgentError
        When the solver rejects an input, does not converge, or returns non-finite values.
    """
    cfg = config or AgentConfig()
    try:
        with torch.no_grad():
            sol = mpc_plan(
                model.params, model.cost, problem.x0_c, problem.t_out_c, problem.q_sol_wm2,
                problem.x_target_c, problem.u_min_kw, problem.u_max_kw, cfg.dt_h, cop=cop,
                u_init=u_init,
            )  # fmt: skip
    except (MpcConvergenceError, ValueError) as exc:
        raise AgentError(f"the MPC failed: {exc}") from exc
    if not (bool(torch.isfinite(sol.x).all()) and bool(torch.isfinite(sol.u).all())):
        raise AgentError("the MPC returned non-finite values")
    return HourPlan(sol.x, sol.u, sol.iterations)


__all__ = [
    "AgentConfig",
    "AgentError",
    "AgentModel",
    "CalibrationState",
    "HourPlan",
    "InitialFit",
    "LearningError",
    "StateUpdate",
    "calibrate_online",
    "calibration_problems",
    "data_from_series",
    "hour_problem",
    "initial_fit",
    "plan",
    "recalibrate",
    "update_state",
]
