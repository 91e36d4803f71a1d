"""Steps 2–7 of the cycle on loaded inputs: the agent's calls, no database.

The outcome is a :class:`~service.cycle.planning.decision.Decision`: what to store (a new
parameter version, the learning watermark, the rejection run, the calibration mark) and
either a plan or the failure that makes the hour fall back. Learning that succeeded
before a later step failed is kept: a stale thermostat reading does not throw away an
accepted update.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from numpy.typing import NDArray

from controller.agent import hourly as agent
from controller.learning import PlanningProblems
from controller.units import HOUR_S
from service.core.timeutil import iso
from service.cycle.errors import (
    CycleError,
    ForecastMissingError,
    ImplausibleReadingError,
    LearningRejectedError,
    NoModelError,
    NotEnoughHistoryError,
    SolverError,
    StaleTemperatureError,
    UnexpectedError,
)
from service.cycle.hour_inputs import CycleInputs, home_problem_options, reward_weights_of
from service.cycle.planning import learn, model_structure
from service.cycle.planning.decision import Decision, finish_version
from service.cycle.timing import PhaseTimer

log = logging.getLogger("bldgctl.cycle")


def compute(
    inputs: CycleInputs,
    cfg: agent.AgentConfig,
    timer: PhaseTimer,
    *,
    min_history_h: int,
    online_window_h: int,
) -> Decision:
    """Learn and plan for one building and hour; failures end up in ``Decision.error``."""
    v = inputs.version
    d = Decision(base_version=None if v is None else v.version)
    try:
        _learn_and_plan(inputs, cfg, timer, d, min_history_h, online_window_h)
    except CycleError as exc:
        d.error = exc
    except Exception as exc:  # a bug must cost one hour of one building, not the cycle
        log.exception("cycle of %s at %s failed", inputs.building_id, iso(inputs.hour_ts))
        d.error = UnexpectedError(f"internal error ({type(exc).__name__}); see the daemon log")
    finish_version(inputs, d)
    if d.error is not None:
        log.warning("%s %s: fallback: %s", inputs.building_id, iso(inputs.hour_ts), d.error)
    return d


def _learn_and_plan(
    inputs: CycleInputs,
    cfg: agent.AgentConfig,
    timer: PhaseTimer,
    d: Decision,
    min_history_h: int,
    online_window_h: int,
) -> None:
    v = inputs.version
    weights = reward_weights_of(inputs)
    last_hour = inputs.hour_ts - HOUR_S
    if not inputs.fitted:
        covered = inputs.covered_hours
        if covered >= min_history_h:
            with timer.phase("fit"):
                learn.initial_fit(inputs, cfg, d, weights)
                model_structure.choose_after_fit(inputs, cfg, d)
        elif v is not None and v.theta_cost is not None:
            d.model = learn.model_of(v)
            d.learning["initial_fit"] = f"waiting: {covered} of {min_history_h} hours covered"
        else:
            raise NotEnoughHistoryError(
                f"not enough history for the first fit: {covered} of {min_history_h} hours "
                "covered, and no parameters were given"
            )
    else:
        if v is None or v.theta_cost is None:
            raise NoModelError("no model: no parameter version was learned before this hour")
        d.model = learn.model_of(v)
        model_structure.start(d, v)
        if inputs.new_hours:
            with timer.phase("learn"):
                if model_structure.is_two_node(d):
                    model_structure.learn_two_node(inputs, cfg, d, online_window_h, last_hour)
                else:
                    learn.online_update(inputs, cfg, d, online_window_h, last_hour)
                model_structure.recover(inputs, cfg, d)
        elif inputs.rejections >= cfg.max_rejections:
            raise LearningRejectedError(
                f"learning was rejected {inputs.rejections} times in a row while the model "
                "predicts the house poorly"
            )
    assert d.model is not None
    if inputs.calibration_mode == "initial" and inputs.needs_calibration and inputs.fitted:
        with timer.phase("calibrate"):
            learn.recalibrate(inputs, cfg, d, weights)
    if isinstance(d.learning.get("online_update"), dict) and d.learning["online_update"].get(
        "fallback"
    ):
        raise LearningRejectedError(d.learning["online_update"]["fallback"])
    check_plannable(inputs)
    problem = plan_problem(inputs)
    # Learning (and its watermark) starts with the first fit; an operator's θ only plans.
    if inputs.calibration_mode == "online" and inputs.fitted and inputs.new_hours:
        with timer.phase("calibrate"):
            learn.online_calibration(inputs, cfg, d, weights, problem)
    u_init = warm_start_u(inputs)
    with timer.phase("solve"):
        try:
            if model_structure.is_two_node(d):
                result = model_structure.plan_two_node(inputs, cfg, d, problem, u_init)
            else:
                result = agent.plan(d.model, problem, cfg, u_init=u_init)
        except agent.AgentError as exc:
            raise SolverError(str(exc)) from exc
    record_plan(d, result, 0)


def record_plan(d: Decision, result: agent.HourPlan, b: int) -> None:
    """Building ``b`` of a (possibly batched) plan into its decision; the batched cycle
    calls this too, so whatever a plan records is recorded there as well."""
    d.x_c = result.x_c[b].numpy().copy()
    d.u_kw = result.u_kw[b].numpy().copy()
    if result.kappa is not None:
        d.learning["tariff_kappa"] = float(result.kappa[b])


def check_plannable(inputs: CycleInputs) -> None:
    """Raise the fallback's reason when the hour cannot be planned: no fresh indoor
    temperature to start from, indoor readings that are stuck or jump (readings.py), or
    weather missing for some hour of the horizon."""
    if inputs.x0_c is None:
        newest = "none" if inputs.newest_sample_ts is None else iso(inputs.newest_sample_ts)
        raise StaleTemperatureError(
            f"no fresh indoor temperature: none in the {inputs.x0_max_age_s // 60} minutes "
            f"before {iso(inputs.hour_ts)} (newest sample: {newest})"
        )
    if inputs.reading_problem is not None:
        raise ImplausibleReadingError(f"indoor readings not trusted: {inputs.reading_problem}")
    fc = inputs.forecast
    if not fc.complete:
        gaps = sum(1 for s in fc.source if s == "missing")
        raise ForecastMissingError(
            f"no forecast and no persistence for {gaps} of {len(fc.source)} hours from "
            f"{iso(inputs.hour_ts)}"
        )


def plan_problem(inputs: CycleInputs) -> PlanningProblems:
    """This hour's planning problem of one building (a batch of one); the fleet's batched
    cycle (:mod:`service.cycle.scheduling.fleet_hour`) stacks these, so every per-building rule of
    the problem (targets, bounds, forecast) lives here or in
    :func:`controller.agent.hourly.hour_problem`. Call :func:`check_plannable` first."""
    assert inputs.x0_c is not None
    fc = inputs.forecast

    def row(values: NDArray[np.float64]) -> torch.Tensor:
        return torch.as_tensor(values, dtype=torch.float64)[None]

    u_max = torch.tensor([inputs.u_max_kw], dtype=torch.float64)
    return agent.hour_problem(
        torch.tensor([inputs.x0_c], dtype=torch.float64), row(fc.t_out_c), row(fc.q_sol_wm2),
        row(inputs.plan_target_c), u_max, **home_problem_options(inputs),
    )  # fmt: skip


def warm_start_u(inputs: CycleInputs) -> torch.Tensor | None:
    """(1, T, 2) last hour's plan shifted by an hour and clipped to the limits, or None."""
    if inputs.previous_u_kw is None:
        return None
    u_max = torch.tensor([inputs.u_max_kw], dtype=torch.float64)
    u_init = torch.as_tensor(inputs.previous_u_kw)[None].clamp(min=0.0)
    return torch.minimum(u_init, u_max[:, None, :])
