r"""Calibration of θ_cost against the Eq. 7 reward through the differentiable MPC.

Derivations and details: docs/learning.md, "Calibration of θ_cost (Eq. 7)".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from controller.defaults import CALIBRATION_MAX_ITER
from controller.learning.cost_optimizer import AdamSettings, CalibrationState, adam_ascent
from controller.learning.errors import LearningError
from controller.learning.planning import (
    PlanningProblems,
    RewardWeights,
    initial_cost_guess,
    repeat_problems,
    reward_gradient,
)
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel


@dataclass(frozen=True)
class OnlineCalibrationStep:
    """Outcome of one hour of online calibration for B buildings.

    Attributes
    ----------
    state:
        The updated optimiser state, to store until the next hour.
    reward_before:
        (B,) mean Eq. 7 reward ($) of the plans made with θ_cost before the step(s).
    cost:
        θ_cost after the step(s), positive.
    """

    state: CalibrationState
    reward_before: Tensor
    cost: CostParams


def online_calibration_step(
    state: CalibrationState,
    params: ThermalParams,
    problems: PlanningProblems,
    weights: RewardWeights,
    *,
    settings: AdamSettings | None = None,
    steps: int = 1,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> OnlineCalibrationStep:
    """Gradient-ascent step(s) on the Eq. 7 reward of this hour's plan w.r.t. log θ_cost.

    Parameters
    ----------
    state:
        The persisted optimiser state (B buildings).
    params:
        The current θ_state (B,), held fixed.
    problems:
        This hour's planning problem(s): typically one per building, the current state
        and the 24-hour forecast.
    weights:
        Eq. 7 prices.
    settings:
        Adam settings (default :class:`AdamSettings`).
    steps:
        Steps per hour (the paper takes one).
    dt_h, cop:
        Step length (hours) and COP model.
    """
    if steps < 1:
        raise LearningError(f"steps: must be ≥ 1, got {steps}")
    _check_state(state, params.batch_size)
    _check_problems(params.batch_size, problems)
    settings = settings or AdamSettings()
    reward_before = None
    for _ in range(steps):
        reward, grad = reward_gradient(params, state.raw, problems, weights, dt_h=dt_h, cop=cop)
        reward_before = reward if reward_before is None else reward_before
        state = adam_ascent(state, grad, settings)
    assert reward_before is not None
    return OnlineCalibrationStep(state=state, reward_before=reward_before, cost=state.cost)


@dataclass(frozen=True)
class InitialCalibrationConfig:
    """Options of :func:`initial_calibration`.

    Attributes
    ----------
    lr, decay:
        Adam step in log θ_cost at iteration k is ``lr·decay^k`` (the decay makes the
        iterates converge although the piecewise-linear reward has kinks where the
        gradient never vanishes).
    tol:
        Converged when every θ_cost component changes by less than this fraction in
        one iteration.
    max_iter:
        Iteration limit.
    o_multipliers:
        Starts: the initial O times each of these (see :func:`initial_calibration`).
    """

    lr: float = 0.1
    decay: float = 0.95
    tol: float = 1e-3
    max_iter: int = CALIBRATION_MAX_ITER
    o_multipliers: tuple[float, ...] = (0.1, 1.0, 10.0)
    adam: AdamSettings = field(default_factory=AdamSettings)

    def __post_init__(self) -> None:
        if not self.lr > 0 or not 0 < self.decay <= 1:
            raise LearningError(f"lr: need lr > 0 and decay in (0, 1], got {self.lr}, {self.decay}")
        if not self.o_multipliers or not all(m > 0 for m in self.o_multipliers):
            raise LearningError(f"o_multipliers: need positive values, got {self.o_multipliers}")
        if not self.tol > 0 or self.max_iter < 1:
            raise LearningError(
                f"tol: need tol > 0 and max_iter ≥ 1, got {self.tol}, {self.max_iter}"
            )


@dataclass(frozen=True)
class InitialCalibrationResult:
    """Outcome of :func:`initial_calibration`; histories are (I + 1, B[, 3]).

    Attributes
    ----------
    cost:
        θ_cost with the highest mean reward seen (the start included).
    converged:
        (B,) bool, the relative-change criterion was met within ``max_iter``.
    iterations:
        (B,) iterations taken.
    reward_history:
        Mean Eq. 7 reward over the problems ($) at each iterate.
    cost_history:
        θ_cost at each iterate, columns O, R1, R2.
    """

    cost: CostParams
    converged: Tensor
    iterations: Tensor
    reward_history: Tensor
    cost_history: Tensor

    @property
    def reward_initial(self) -> Tensor:
        """(B,) reward of the first iterate, $."""
        return self.reward_history[0]

    @property
    def reward_best(self) -> Tensor:
        """(B,) best reward over the iterations, $."""
        return self.reward_history.amax(0)


def initial_calibration(
    params: ThermalParams,
    problems: PlanningProblems,
    weights: RewardWeights,
    init_cost: CostParams | None = None,
    config: InitialCalibrationConfig | None = None,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> InitialCalibrationResult:
    """Iterate plan → Eq. 7 → projected Adam step on log θ_cost until θ_cost converges.

    The iteration runs from several starts per building, ``init_cost`` with O multiplied
    by each of ``config.o_multipliers`` (the comfort–energy axis; the common scale does
    not matter), batched with the problems; the start whose best iterate has the highest
    reward wins. Several starts matter because the reward is piecewise linear: from a
    start whose plan saturates (always off, or bang-bang at full power) the gradient is
    small or zero, and the decaying step can travel only about ``lr / (1 − decay)`` in
    log θ_cost (2, i.e. a factor e² ≈ 7, by default).

    Parameters
    ----------
    params:
        θ_state (B,), held fixed (the model the MPC plans with).
    problems:
        Representative planning problems: several start states and forecast days per
        building (every building needs at least one).
    weights:
        Eq. 7 prices.
    init_cost:
        Start (B,); defaults to :func:`initial_cost_guess` with each building's maxima.
    config:
        Options; defaults to :class:`InitialCalibrationConfig`.
    dt_h, cop:
        Step length (hours) and COP model.

    Returns
    -------
    InitialCalibrationResult
        For the winning start of each building.
    """
    cfg = config or InitialCalibrationConfig()
    B = params.batch_size
    _check_problems(B, problems)
    if init_cost is None:
        u_max = torch.stack([problems.u_max_kw[problems.building == b].amax(0) for b in range(B)])
        init_cost = initial_cost_guess(weights, u_max, problems.t_out_c.shape[1])
    if init_cost.batch_size != B:
        raise LearningError(f"init_cost: {init_cost.batch_size} buildings, but params have {B}")
    S = len(cfg.o_multipliers)
    # Start j of building b is batch entry j·B + b.
    starts = init_cost.stack().to(torch.float64).repeat(S, 1)
    starts[:, 0] *= torch.tensor(cfg.o_multipliers, dtype=torch.float64).repeat_interleave(B)
    expanded = repeat_problems(problems, S, B)
    all_params = ThermalParams.from_tensor(params.stack().repeat(S, 1))
    runs = _iterate(all_params, expanded, weights, CostParams(*starts.unbind(1)), cfg, dt_h, cop)
    best_reward = runs.reward_history.amax(0).reshape(S, B)
    pick = best_reward.argmax(0) * B + torch.arange(B)
    return InitialCalibrationResult(
        cost=runs.cost.select(pick),
        converged=runs.converged[pick],
        iterations=runs.iterations[pick],
        reward_history=runs.reward_history[:, pick],
        cost_history=runs.cost_history[:, pick],
    )


def _iterate(
    params: ThermalParams,
    problems: PlanningProblems,
    weights: RewardWeights,
    init_cost: CostParams,
    cfg: InitialCalibrationConfig,
    dt_h: float,
    cop: CopModel,
) -> InitialCalibrationResult:
    """The calibration iteration from one start per batch entry."""
    B = params.batch_size
    state = CalibrationState.start(init_cost)
    active = torch.ones(B, dtype=torch.bool)
    iterations = torch.zeros(B, dtype=torch.int64)
    rewards, costs = [], [state.raw.exp()]
    for k in range(cfg.max_iter + 1):
        reward, grad = reward_gradient(params, state.raw, problems, weights, dt_h=dt_h, cop=cop)
        rewards.append(reward)
        if k == cfg.max_iter or not bool(active.any()):
            break
        new = adam_ascent(state, grad, cfg.adam, lr=cfg.lr * cfg.decay**k, active=active)
        change = (new.raw - state.raw).abs().amax(1).expm1()  # max relative change of θ_cost
        iterations = iterations + active.to(torch.int64)
        active = active & (change >= cfg.tol)
        state = new
        costs.append(state.raw.exp())
    reward_history = torch.stack(rewards)
    cost_history = torch.stack(costs[: reward_history.shape[0]])
    best = reward_history.argmax(0)
    best_cost = cost_history[best, torch.arange(B)]
    return InitialCalibrationResult(
        cost=CostParams(*best_cost.unbind(1)),
        converged=~active,
        iterations=iterations,
        reward_history=reward_history,
        cost_history=cost_history,
    )


def _check_state(state: CalibrationState, batch: int) -> None:
    if state.raw.shape[0] != batch:
        raise LearningError(
            f"calibration_state: {state.raw.shape[0]} buildings, but params have {batch}"
        )


def _check_problems(batch: int, problems: PlanningProblems) -> None:
    if problems.count == 0:
        raise LearningError("problems: need at least one planning problem")
    if int(problems.building.max()) >= batch or int(problems.building.min()) < 0:
        raise LearningError(f"problems.building: indices must lie in [0, {batch})")
    seen = torch.zeros(batch, dtype=torch.bool)
    seen[problems.building] = True
    if not bool(seen.all()):
        b = int((~seen).nonzero()[0, 0])
        raise LearningError(f"problems: building {b} has no planning problem")
