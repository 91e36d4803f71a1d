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
has converged; that is no reason to stop planning. A run of ``max_rejections`` rejections
makes :func:`update_state` ask for the fallback only where the parameters in use also
predict the held-out day badly (24-hour rollout MSE above ``rejection_max_mse_c2``):
the model no longer describes the house and learning cannot repair it. With
``rejection_max_mse_c2 = 0`` every run of rejections falls back.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from controller.learning import (
    AdamSettings,
    CalibrationState,
    HourlyData,
    ImitationConfig,
    InitialCalibrationConfig,
    LearningError,
    OnlineConfig,
    OnlineResult,
    PlanningProblems,
    RewardWeights,
    SysIdConfig,
    cut_windows,
    fit_state_multistart,
    identifiability,
    imitate,
    initial_calibration,
    initial_cost_guess,
    online_calibration_step,
    online_update,
    state_loss,
)
from controller.model import DEFAULT_COP, CopModel
from controller.mpc import MpcConvergenceError, mpc_plan
from controller.params import CostParams, ParamBounds, ThermalParams
from controller.resample import HourlySeries


class AgentError(ValueError):
    """The agent cannot produce a model or a plan; the message says why, in words."""


@dataclass(frozen=True)
class AgentConfig:
    """Options of every agent step (defaults suit a few weeks of hourly history).

    Attributes
    ----------
    sysid, sysid_starts:
        Warm-start system identification (Levenberg–Marquardt) and its number of starts.
    imitation:
        Imitation learning (Eq. 6) options.
    online:
        Hourly θ_state update and its guard.
    calibration, calibration_adam:
        Initial calibration (Eq. 7) options and the Adam settings of online calibration.
    calibration_windows, calibration_stride_h:
        Planning problems of the initial calibration: the most recent ``calibration_windows``
        fully observed 24-hour windows of the history, one every ``calibration_stride_h``.
    max_rejections, rejection_max_mse_c2:
        When a run of guard rejections asks for the fallback (module docstring).
    horizon_h, dt_h:
        Planning horizon (steps) and step length (hours).
    """

    sysid: SysIdConfig = field(default_factory=lambda: SysIdConfig(optimizer="lm", epochs=30))
    sysid_starts: int = 4
    imitation: ImitationConfig = field(default_factory=lambda: ImitationConfig(epochs=30))
    online: OnlineConfig = field(default_factory=OnlineConfig)
    calibration: InitialCalibrationConfig = field(default_factory=InitialCalibrationConfig)
    calibration_adam: AdamSettings = field(default_factory=AdamSettings)
    calibration_windows: int = 8
    calibration_stride_h: int = 12
    max_rejections: int = 2
    rejection_max_mse_c2: float = 0.5
    horizon_h: int = 24
    dt_h: float = 1.0

    def __post_init__(self) -> None:
        if self.sysid_starts < 1 or self.calibration_windows < 1 or self.calibration_stride_h < 1:
            raise AgentError("sysid_starts, calibration_windows, calibration_stride_h: need ≥ 1")
        if self.max_rejections < 1 or not self.rejection_max_mse_c2 >= 0:
            raise AgentError("max_rejections ≥ 1 and rejection_max_mse_c2 ≥ 0 are required")

    @property
    def bounds(self) -> ParamBounds:
        """The physical bounds every published θ_state must lie in."""
        return self.imitation.bounds


@dataclass(frozen=True)
class AgentModel:
    """What the agent plans with, for B buildings: θ_state, θ_cost and the Adam state of
    online calibration (whose ``cost`` is θ_cost)."""

    params: ThermalParams
    calibration: CalibrationState

    @property
    def cost(self) -> CostParams:
        return self.calibration.cost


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


def calibration_problems(
    data: HourlyData, target_c: Tensor, u_max_kw: Tensor, config: AgentConfig
) -> PlanningProblems:
    """Start states and forecast days for calibration: each building's most recent
    ``config.calibration_windows`` fully observed windows of the history.

    ``target_c`` (B, N) is the comfort target at the start of each hour; ``u_max_kw`` (B, 2).
    """
    win = cut_windows(data, target_c, config.horizon_h, config.calibration_stride_h)
    keep = torch.cat(
        [
            (win.building == b).nonzero()[-config.calibration_windows :, 0]
            for b in range(data.batch_size)
        ]
    )
    problems = PlanningProblems.from_windows(win, u_max_kw)
    fields = PlanningProblems.__dataclass_fields__
    return PlanningProblems(*(getattr(problems, f)[keep] for f in fields))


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
    if init is None:
        warm = fit_state_multistart(data, cfg.sysid, starts=cfg.sysid_starts, cop=cop)
        start = warm.params
    else:
        start = init
    with torch.no_grad():
        start_loss = state_loss(start, data, window, dt_h=cfg.dt_h, cop=cop)
    guess = initial_cost_guess(weights, u_max, cfg.horizon_h)
    imit = imitate(data, target_c, u_max, start, init_cost or guess, cfg.imitation, cop=cop)
    imit_loss = imit.loss_state[-1]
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
    problems = calibration_problems(data, target_c, u_max, cfg)
    cost, reward_before, reward_after = _best_calibration(
        params, problems, weights, [imit.cost, guess], cfg, cop
    )
    with torch.no_grad():
        final_loss = state_loss(params, data, window, dt_h=cfg.dt_h, cop=cop)
        one_step = state_loss(params, data, 1, dt_h=cfg.dt_h, cop=cop)
    ident = identifiability(
        params, data, window_h=window, bounds=cfg.bounds, dt_h=cfg.dt_h, cop=cop
    )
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
    current θ_cost and from :func:`initial_cost_guess`; θ_state unchanged. For B = 1 the
    info dict holds the rewards before and after ($)."""
    cfg = config or AgentConfig()
    u_max = torch.as_tensor(u_max_kw, dtype=data.t_in_c.dtype)
    problems = calibration_problems(data, target_c, u_max, cfg)
    guess = initial_cost_guess(weights, u_max, cfg.horizon_h)
    cost, before, after = _best_calibration(
        model.params, problems, weights, [model.cost, guess], cfg, cop
    )
    info = {"reward_before_usd": float(before[0]), "reward_after_usd": float(after[0])}
    return AgentModel(model.params, CalibrationState.start(cost)), info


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
