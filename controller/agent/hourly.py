r"""The hourly learn-and-plan agent of bldgctl, without any I/O, batched over buildings.

The service's hourly cycle and the simulator's learned controllers call exactly these
functions; they differ only in where the data come from and where the results go.

Derivations and details: docs/learning.md, "The hourly agent".
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from controller.agent.comfort_floor import DEFAULT_MIN_INDOOR_C, enforce_floor, floor_target
from controller.agent.config import AgentConfig, AgentError, AgentModel
from controller.agent.fit import InitialFit, calibration_problems, initial_fit, recalibrate
from controller.agent.problem import (
    HourProblem,
    band_target,
    choose_kappa,
    enforce_equipment,
    equipment_bounds,
    stack_problems,
)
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
from controller.learning.anomalies import anomalous_hours, exclude_hours
from controller.model.params import ThermalParams
from controller.model.thermal import DEFAULT_COP, CopModel
from controller.mpc import MpcConvergenceError, mpc_plan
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
    ``anomalous_hours`` (B,) int: heat-pump hours of the window excluded from the update
    as COP anomalies (:mod:`controller.learning.anomalies`).
    """

    result: OnlineResult
    skipped: Tensor
    rejections: Tensor
    fallback: Tensor
    anomalous_hours: Tensor | None = None

    @property
    def params(self) -> ThermalParams:
        """θ_state after the update (the accepted candidate, else the previous), each field (B,)."""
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

    Heat-pump hours whose one-step innovation under ``last`` is a robust outlier (COP
    anomalies, :func:`~controller.learning.anomalies.anomalous_hours`) are excluded from
    the update and from its guard, as defrost hours are.

    Parameters
    ----------
    last:
        The last accepted θ_state, each field (B,).
    window:
        (B, N) recent hourly data.
    rejections:
        (B,) int: the run of counted rejections before this hour (see :class:`StateUpdate`).
    config:
        Options; defaults to :class:`AgentConfig`.
    cop:
        COP model of the heat pump.

    Returns
    -------
    StateUpdate
        The new θ_state, the guard's verdict and the new run of rejections, per building.
    """
    cfg = config or AgentConfig()
    oc = cfg.online
    flagged = anomalous_hours(last, window, threshold=cfg.anomaly_threshold, dt_h=cfg.dt_h, cop=cop)
    window = exclude_hours(window, flagged)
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
    return StateUpdate(result, skipped, count, fallback, flagged.sum(1))


def hour_problem(
    x0_c: Tensor,
    t_out_c: Tensor,
    q_sol_wm2: Tensor,
    x_target_c: Tensor,
    u_max_kw: Tensor,
    *,
    price_usd_per_kwh: Tensor | None = None,
    w_c: Tensor | None = None,
    w_d: Tensor | None = None,
    band_c: Tensor | None = None,
    hp_lockout_below_c: Tensor | None = None,
    bh_lockout_above_c: Tensor | None = None,
    power_cap_kw: Tensor | None = None,
    hp_min_kw: Tensor | None = None,
    away_steps: Tensor | None = None,
    min_indoor_c: Tensor | None = None,
) -> HourProblem:
    """This hour's planning problem per building, with the home's rules
    (:mod:`controller.agent.problem`).

    Parameters
    ----------
    x0_c:
        (B,) indoor temperature now, °C.
    t_out_c, q_sol_wm2:
        (B, T) forecast outdoor temperature (°C) and solar irradiance (W/m²).
    x_target_c:
        (B, T) target for the temperature at the end of each step (hold, away or comfort
        schedule), °C.
    u_max_kw:
        (B, 2) heat-pump and backup-heater limits, kW.
    price_usd_per_kwh:
        (B, T) hourly tariff, $/kWh (default: flat 0.15).
    w_c, w_d:
        (B,) Eq. 7 comfort ($/°C·h) and demand ($/kW) prices.
    band_c:
        (B,) comfort band, °C.
    hp_lockout_below_c, bh_lockout_above_c:
        (B,) lockout temperatures of the heat pump and the backup heater, °C (NaN: none).
    power_cap_kw:
        (B,) cap on P_HP + P_BH, kW (inf: none).
    hp_min_kw:
        (B,) minimum modulation of the heat pump, kW (0: none).
    away_steps:
        (B, T) bool: steps ending in an away period, where only being colder than the
        target costs, so the plan pre-heats for the return (default: none).

    min_indoor_c:
        (B,) the comfort floor, °C (default: none): the MPC tracks the target raised to it,
        and no plan predicts below it (:mod:`controller.agent.comfort_floor`).

    Returns
    -------
    HourProblem
        The problem, one per building.
    """
    B, T = t_out_c.shape
    dtype = t_out_c.dtype

    def per_building(value: Tensor | None, default: float) -> Tensor:
        if value is None:
            return torch.full((B,), default, dtype=dtype)
        return torch.as_tensor(value, dtype=dtype).reshape(B)

    band = per_building(band_c, 0.0)
    cap = per_building(power_cap_kw, float("inf"))
    lo, hi = equipment_bounds(
        t_out_c, torch.as_tensor(u_max_kw, dtype=dtype),
        hp_lockout_below_c=per_building(hp_lockout_below_c, float("nan")),
        bh_lockout_above_c=per_building(bh_lockout_above_c, float("nan")),
        power_cap_kw=cap,
    )  # fmt: skip
    floor = floor_hi = None
    if min_indoor_c is not None:
        floor = per_building(min_indoor_c, DEFAULT_MIN_INDOOR_C)
        _, floor_hi = equipment_bounds(
            t_out_c, torch.as_tensor(u_max_kw, dtype=dtype),
            hp_lockout_below_c=per_building(hp_lockout_below_c, float("nan")),
            bh_lockout_above_c=torch.full((B,), float("nan"), dtype=dtype), power_cap_kw=cap,
        )  # fmt: skip
        x_target_c = floor_target(x_target_c, floor)
    price = (
        torch.full((B, T), 0.15, dtype=dtype)
        if price_usd_per_kwh is None
        else torch.as_tensor(price_usd_per_kwh, dtype=dtype)
    )
    return HourProblem(
        building=torch.arange(B),
        x0_c=x0_c,
        t_out_c=t_out_c,
        q_sol_wm2=q_sol_wm2,
        x_target_c=band_target(x_target_c, band),
        u_min_kw=lo,
        u_max_kw=hi,
        comfort_target_c=x_target_c,
        band_c=band,
        price_usd_per_kwh=price,
        w_c=per_building(w_c, 0.2),
        w_d=per_building(w_d, 0.8),
        hp_min_kw=per_building(hp_min_kw, 0.0),
        power_cap_kw=cap,
        away_steps=(
            torch.zeros((B, T), dtype=torch.bool)
            if away_steps is None
            else torch.as_tensor(away_steps, dtype=torch.bool).reshape(B, T)
        ),
        min_indoor_c=floor,
        u_floor_max_kw=floor_hi,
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

    Parameters
    ----------
    model:
        The agent's model of B buildings.
    problem:
        This hour's planning problem, one per building.
    weights:
        Eq. 7 prices shared by the batch.
    config:
        Options; defaults to :class:`AgentConfig`.
    cop:
        COP model of the heat pump.

    Returns
    -------
    tuple
        The model with the new θ_cost and the (B,) reward of the plan before the step, $.
    """
    cfg = config or AgentConfig()
    step = online_calibration_step(
        model.calibration, model.params, problem, weights, settings=cfg.calibration_adam,
        dt_h=cfg.dt_h, cop=cop,
    )  # fmt: skip
    return AgentModel(model.params, step.state), step.reward_before


@dataclass(frozen=True)
class HourPlan:
    """A 24-hour plan: x (B, T) °C at the end of each step, u (B, T, 2) kW; ``kappa``
    (B,) the tariff weight κ used (:mod:`controller.agent.problem`; 0 for a flat price)."""

    x_c: Tensor
    u_kw: Tensor
    iterations: int
    kappa: Tensor | None = None


def plan(
    model: AgentModel,
    problem: PlanningProblems | HourProblem,
    config: AgentConfig | None = None,
    *,
    u_init: Tensor | None = None,
    cop: CopModel = DEFAULT_COP,
) -> HourPlan:
    """Solve the MPC (Eq. 2) for this hour's problem, warm-started from ``u_init``.

    For an :class:`HourProblem` the home's rules apply: κ is chosen against Eq. 7 when the
    price varies, and the power cap and minimum modulation hold in every planned hour.

    Parameters
    ----------
    model:
        The agent's model of B buildings.
    problem:
        This hour's problem, one per building.
    config:
        Options; defaults to :class:`AgentConfig`.
    u_init:
        Optional (B, T, 2) warm start, kW.
    cop:
        COP model of the heat pump.

    Returns
    -------
    HourPlan
        x (B, T) °C and u (B, T, 2) kW with the solver's diagnostics.

    Raises
    ------
    AgentError
        When the solver rejects an input, does not converge, or returns non-finite values.
    """
    cfg = config or AgentConfig()
    kappa = None
    try:
        with torch.no_grad():
            if isinstance(problem, HourProblem):
                u_lin = None
                if bool(problem.has_tariff.any()):
                    kappa, u_lin = choose_kappa(
                        model.params, model.cost, problem, u_init=u_init, dt_h=cfg.dt_h, cop=cop
                    )
                x, u, iterations = enforce_equipment(
                    model.params, model.cost, problem, u_lin, u_init=u_init, dt_h=cfg.dt_h,
                    cop=cop,
                )  # fmt: skip
                if problem.min_indoor_c is not None and problem.u_floor_max_kw is not None:
                    x, u = enforce_floor(
                        model.params, problem.x0_c, problem.t_out_c, problem.q_sol_wm2, x, u,
                        problem.min_indoor_c, problem.u_floor_max_kw,
                        power_cap_kw=problem.power_cap_kw, hp_min_kw=problem.hp_min_kw,
                        dt_h=cfg.dt_h, cop=cop,
                    )  # fmt: skip
            else:
                sol = mpc_plan(
                    model.params, model.cost, problem.x0_c, problem.t_out_c, problem.q_sol_wm2,
                    problem.x_target_c, problem.u_min_kw, problem.u_max_kw, cfg.dt_h, cop=cop,
                    u_init=u_init,
                )  # fmt: skip
                x, u, iterations = sol.x, sol.u, sol.iterations
    except (MpcConvergenceError, ValueError) as exc:
        raise AgentError(f"the MPC failed: {exc}") from exc
    if not (bool(torch.isfinite(x).all()) and bool(torch.isfinite(u).all())):
        raise AgentError("the MPC returned non-finite values")
    return HourPlan(x, u, iterations, kappa)


__all__ = [
    "AgentConfig",
    "AgentError",
    "AgentModel",
    "CalibrationState",
    "HourPlan",
    "HourProblem",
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
    "stack_problems",
    "update_state",
]
