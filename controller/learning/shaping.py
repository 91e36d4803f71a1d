r"""An hourly-shaped quadratic cost: the general form of Eq. 2, calibrated against Eq. 7.

The paper fixes :math:`p_k = -O\,x_{target,k}` and :math:`s_k = 0` in Eq. 2, leaving
θ_cost = (O, R1, R2). That cost cannot express two features of the Eq. 7 reward:

* its energy and peak terms are *linear* in power: a quadratic control cost has zero
  marginal cost at zero power, so the MPC always mixes a little backup heat (at COP 1)
  into every hour the heat pump runs, and every such hour raises the daily peak;
* its discomfort is *linear* in the error: a quadratic tracking cost chases a large
  error (the morning step of the comfort schedule) with a burst of power, where Eq. 7
  prefers a slower ramp on the heat pump and a lower daily peak.

Derivations and details: docs/learning.md, "The hourly-shaped cost".
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

from controller.learning.away import away_steps_of, plan_tracking
from controller.learning.cost_optimizer import AdamSettings
from controller.learning.errors import LearningError
from controller.learning.planning import (
    PlanningProblems,
    RewardWeights,
    problem_reward,
    repeat_problems,
)
from controller.learning.windows import per_building_mean
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel
from controller.mpc import MpcConvergenceError, MpcSolution

N_SCALE = 5  # log O, log R1, log R2, log S1, log S2
N_HOURS = 24


@dataclass(frozen=True)
class ShapedCost:
    """θ_cost with its hourly shape for B buildings; ``raw`` is (B, 5 + 24).

    Columns: log O, log R1, log R2, log S1, log S2, then δ_0 … δ_23 (°C).
    """

    raw: Tensor

    @classmethod
    def start(cls, cost: CostParams, linear: Tensor, offsets_c: Tensor | None = None) -> ShapedCost:
        """From θ_cost (B,), linear weights (B, 2) > 0 and optional offsets (B, 24) °C."""
        B = cost.batch_size
        lin = torch.as_tensor(linear, dtype=torch.float64).expand(B, 2)
        if not bool((lin > 0).all()):
            raise LearningError("linear: the linear weights must be positive")
        off = torch.zeros(B, N_HOURS, dtype=torch.float64) if offsets_c is None else offsets_c
        logs = torch.cat([cost.to_raw().to(torch.float64), lin.log()], dim=1)
        return cls(torch.cat([logs, off.to(torch.float64).expand(B, N_HOURS)], dim=1).detach())

    @property
    def cost(self) -> CostParams:
        """θ_cost = (O, R1, R2)."""
        return CostParams.from_raw(self.raw[:, :3])

    @property
    def linear(self) -> Tensor:
        """(B, 2) linear control weights S1, S2."""
        return self.raw[:, 3:N_SCALE].exp()

    @property
    def offsets_c(self) -> Tensor:
        """(B, 24) tracking-target offset per local hour of the day, °C."""
        return self.raw[:, N_SCALE:]

    def to_json(self) -> list[dict[str, object]]:
        """Per building ``{"O", "R1", "R2", "S1", "S2", "offsets_c": [24 values]}``."""
        rows: list[dict[str, object]] = []
        for b, (o, r1, r2) in enumerate(self.cost.stack().tolist()):
            s1, s2 = self.linear[b].tolist()
            rows.append(
                {
                    "O": o,
                    "R1": r1,
                    "R2": r2,
                    "S1": s1,
                    "S2": s2,
                    "offsets_c": self.offsets_c[b].tolist(),
                }
            )
        return rows


def hours_of_steps(first_hour_of_day: Tensor, horizon: int) -> Tensor:
    """(P, T) local hour (0–23) in which each step ends, from the (P,) hour of day at
    which each problem starts (its first step ends one hour later)."""
    start = torch.as_tensor(first_hour_of_day, dtype=torch.int64)
    return (start[:, None] + 1 + torch.arange(horizon)) % N_HOURS


def plan_shaped(
    params: ThermalParams,
    raw: Tensor,
    problems: PlanningProblems,
    hour_of_step: Tensor,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
    u_init: Tensor | None = None,
) -> MpcSolution:
    """The MPC plan of every problem with its building's shaped cost ``raw``.

    Problems with away steps are planned one-sidedly there, about the shifted target
    (:mod:`controller.learning.away`).

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    raw:
        (B, 29) shaped cost.
    problems:
        P planning problems over the B buildings.
    hour_of_step:
        (P, T) local hour in which each step ends.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    u_init:
        Optional (P, T, 2) warm start, kW.

    Returns
    -------
    MpcSolution
        The plans, (P, T).

    Raises
    ------
    LearningError
        If the MPC rejects an input or fails to converge.
    """
    b = problems.building
    if tuple(hour_of_step.shape) != tuple(problems.x_target_c.shape):
        raise LearningError(
            f"hour_of_step: shape {tuple(hour_of_step.shape)} does not match the problems' "
            f"{tuple(problems.x_target_c.shape)}"
        )
    shape = raw[b]
    cost = CostParams.from_raw(shape[:, :3])
    linear = shape[:, 3:N_SCALE].exp()[:, None, :].expand(-1, hour_of_step.shape[1], 2)
    offsets = torch.gather(shape[:, N_SCALE:], 1, hour_of_step)
    try:
        return plan_tracking(
            params.select(b),
            cost,
            problems.x0_c,
            problems.t_out_c,
            problems.q_sol_wm2,
            problems.x_target_c + offsets,
            problems.u_min_kw,
            problems.u_max_kw,
            away_steps_of(problems),
            dt_h=dt_h,
            cop=cop,
            u_lin=linear,
            u_init=u_init,
        )
    except (MpcConvergenceError, ValueError) as exc:
        raise LearningError(f"mpc: planning failed: {exc}") from exc


def shaped_reward_gradient(
    params: ThermalParams,
    raw: Tensor,
    problems: PlanningProblems,
    hour_of_step: Tensor,
    weights: RewardWeights,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> tuple[Tensor, Tensor]:
    """The mean Eq. 7 reward over each building's problems and its gradient with respect to
    ``raw``; scored against the unshifted comfort target, one-sided on away steps.

    Parameters
    ----------
    params:
        θ_state, each field (B,).
    raw:
        (B, 29) shaped cost.
    problems:
        P planning problems over the B buildings.
    hour_of_step:
        (P, T) local hour in which each step ends.
    weights:
        Eq. 7 prices.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.

    Returns
    -------
    tuple of Tensor
        (B,) reward in $ and its (B, 29) gradient.
    """
    leaf = raw.detach().clone().requires_grad_(True)
    plan = plan_shaped(params.detach(), leaf, problems, hour_of_step, dt_h=dt_h, cop=cop)
    reward = problem_reward(plan, problems, weights, dt_h=dt_h)
    mean = per_building_mean(reward, problems.building, raw.shape[0])
    (grad,) = torch.autograd.grad(mean.sum(), leaf)
    return mean.detach(), grad


@dataclass(frozen=True)
class ShapedCalibrationState:
    """Adam state of the shaped calibration for B buildings (persisted between hours)."""

    shaped: ShapedCost
    m: Tensor
    v: Tensor
    step: Tensor

    @classmethod
    def start(cls, shaped: ShapedCost) -> ShapedCalibrationState:
        """The Adam state at the start: zero moments and step counts for each building of
        ``shaped``.
        """
        zeros = torch.zeros_like(shaped.raw)
        B = shaped.raw.shape[0]
        return cls(shaped, zeros, zeros.clone(), torch.zeros(B, dtype=torch.int64))


def shaped_ascent(
    state: ShapedCalibrationState,
    grad: Tensor,
    settings: AdamSettings,
    *,
    lr: float | None = None,
    offset_limit_c: float = 5.0,
    active: Tensor | None = None,
) -> ShapedCalibrationState:
    """One Adam ascent step on ``raw``; the five log weights' step keeps their mean.

    Parameters
    ----------
    state:
        The shaped calibration state of B buildings.
    grad:
        (B, 29) ∂reward/∂raw.
    settings:
        The Adam options.
    lr:
        Overrides ``settings.lr``.
    offset_limit_c:
        Largest target offset, °C.
    active:
        (B,) bool: the buildings that step (the others keep their state).

    Returns
    -------
    ShapedCalibrationState
        The state after the step.
    """
    grad = torch.nan_to_num(grad, nan=0.0, posinf=0.0, neginf=0.0)
    B = grad.shape[0]
    act = torch.ones(B, dtype=torch.bool) if active is None else active
    step = state.step + act.to(torch.int64)
    m = settings.beta1 * state.m + (1 - settings.beta1) * grad
    v = settings.beta2 * state.v + (1 - settings.beta2) * grad**2
    t = step.clamp_min(1).to(grad.dtype)[:, None]
    direction = (m / (1 - settings.beta1**t)) / (
        (v / (1 - settings.beta2**t)).sqrt() + settings.eps
    )
    scale = direction[:, :N_SCALE]
    direction = torch.cat([scale - scale.mean(1, keepdim=True), direction[:, N_SCALE:]], dim=1)
    raw = state.shaped.raw + (settings.lr if lr is None else lr) * direction
    raw = torch.cat(
        [
            raw[:, :N_SCALE].clamp(-25.0, 25.0),
            raw[:, N_SCALE:].clamp(-offset_limit_c, offset_limit_c),
        ],
        dim=1,
    )
    keep = act[:, None]
    return ShapedCalibrationState(
        ShapedCost(torch.where(keep, raw, state.shaped.raw)),
        torch.where(keep, m, state.m),
        torch.where(keep, v, state.v),
        step,
    )


@dataclass(frozen=True)
class ShapedCalibrationConfig:
    """Options of :func:`shaped_initial_calibration`.

    Attributes
    ----------
    lr, decay, max_iter:
        Adam step ``lr·decay^k`` at iteration k, for ``max_iter`` iterations.
    o_multipliers:
        Starts: the initial O times each of these.
    linear_fractions:
        Starts: S_j = fraction · R_j · P_j^max (the quadratic cost's marginal at full
        power), for each fraction.
    offset_limit_c:
        Largest tracking-target offset, °C.
    """

    lr: float = 0.1
    decay: float = 0.98
    max_iter: int = 200
    o_multipliers: tuple[float, ...] = (0.1, 1.0, 10.0)
    linear_fractions: tuple[float, ...] = (0.01, 0.1, 1.0)
    offset_limit_c: float = 5.0
    adam: AdamSettings = field(default_factory=AdamSettings)

    def __post_init__(self) -> None:
        if not self.lr > 0 or not 0 < self.decay <= 1 or self.max_iter < 1:
            raise LearningError("lr > 0, decay in (0, 1] and max_iter ≥ 1 are required")
        if not all(m > 0 for m in (*self.o_multipliers, *self.linear_fractions)):
            raise LearningError("o_multipliers, linear_fractions: need positive values")
        if not self.o_multipliers or not self.linear_fractions or not self.offset_limit_c > 0:
            raise LearningError("need at least one start and a positive offset limit")


@dataclass(frozen=True)
class ShapedCalibrationResult:
    """The best shaped cost per building and the mean rewards ($) of its start and best."""

    shaped: ShapedCost
    reward_initial: Tensor
    reward_best: Tensor


def shaped_initial_calibration(
    params: ThermalParams,
    problems: PlanningProblems,
    hour_of_step: Tensor,
    weights: RewardWeights,
    init_cost: CostParams,
    config: ShapedCalibrationConfig | None = None,
    *,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> ShapedCalibrationResult:
    """Calibrate the shaped cost from several starts (batched); per building the best.

    Parameters
    ----------
    params:
        θ_state (B,), held fixed.
    problems, hour_of_step:
        Representative planning problems and the (P, T) local hour each step ends in.
    weights:
        Eq. 7 prices.
    init_cost:
        θ_cost (B,) to start from (e.g. a calibrated θ_cost of the paper's form), with
        zero offsets.
    config:
        Options; defaults to :class:`ShapedCalibrationConfig`.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.
    """
    cfg = config or ShapedCalibrationConfig()
    B = params.batch_size
    u_max = torch.stack([problems.u_max_kw[problems.building == b].amax(0) for b in range(B)])
    starts = []
    for mult in cfg.o_multipliers:
        for frac in cfg.linear_fractions:
            cost = init_cost.stack().to(torch.float64).clone()
            cost[:, 0] *= mult
            linear = (frac * cost[:, 1:] * u_max).clamp_min(1e-9)
            starts.append(ShapedCost.start(CostParams(*cost.unbind(1)), linear).raw)
    S = len(starts)
    raw = torch.cat(starts)  # start j of building b is row j·B + b
    expanded = repeat_problems(problems, S, B)
    hours = hour_of_step.repeat(S, 1)
    all_params = ThermalParams.from_tensor(params.stack().repeat(S, 1))
    state = ShapedCalibrationState.start(ShapedCost(raw))
    best_reward = torch.full((S * B,), -torch.inf, dtype=torch.float64)
    best_raw = raw.clone()
    first = None
    for k in range(cfg.max_iter + 1):
        reward, grad = shaped_reward_gradient(
            all_params, state.shaped.raw, expanded, hours, weights, dt_h=dt_h, cop=cop
        )
        first = reward if first is None else first
        better = reward > best_reward
        best_reward = torch.where(better, reward, best_reward)
        best_raw = torch.where(better[:, None], state.shaped.raw, best_raw)
        if k == cfg.max_iter:
            break
        state = shaped_ascent(
            state, grad, cfg.adam, lr=cfg.lr * cfg.decay**k, offset_limit_c=cfg.offset_limit_c
        )
    assert first is not None
    pick = best_reward.reshape(S, B).argmax(0) * B + torch.arange(B)
    return ShapedCalibrationResult(ShapedCost(best_raw[pick]), first[:B], best_reward[pick])


def shaped_online_step(
    state: ShapedCalibrationState,
    params: ThermalParams,
    problem: PlanningProblems,
    hour_of_step: Tensor,
    weights: RewardWeights,
    *,
    settings: AdamSettings | None = None,
    offset_limit_c: float = 5.0,
    dt_h: float = 1.0,
    cop: CopModel = DEFAULT_COP,
) -> tuple[ShapedCalibrationState, Tensor]:
    """One Adam ascent step on this hour's Eq. 7 reward (online calibration of the shaped
    cost).

    Parameters
    ----------
    state:
        The shaped calibration state of B buildings.
    params:
        θ_state, each field (B,).
    problem:
        This hour's planning problem, one per building.
    hour_of_step:
        (B, T) local hour in which each step ends.
    weights:
        Eq. 7 prices.
    settings:
        The Adam options (default :class:`AdamSettings`).
    offset_limit_c:
        Largest target offset, °C.
    dt_h:
        Step length, hours.
    cop:
        COP model of the heat pump.

    Returns
    -------
    tuple
        The new state and the (B,) reward before the step, $.
    """
    reward, grad = shaped_reward_gradient(
        params, state.shaped.raw, problem, hour_of_step, weights, dt_h=dt_h, cop=cop
    )
    new = shaped_ascent(state, grad, settings or AdamSettings(), offset_limit_c=offset_limit_c)
    return new, reward
