"""Steps 2–7 of the cycle on loaded inputs: the agent's calls, no database.

The outcome is a :class:`Decision`: what to store (a new parameter version, the learning
watermark, the rejection run, the calibration mark) and either a plan or the failure
that makes the hour fall back. Learning that succeeded before a later step failed is
kept: a stale thermostat reading does not throw away an accepted update.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from controller import agent
from controller.learning import (
    CalibrationState,
    LearningError,
    RewardWeights,
    identifiability,
)
from controller.params import CostParams, ThermalParams
from controller.resample import HOUR_S
from service.cycle.errors import (
    CycleError,
    FitError,
    ForecastMissingError,
    LearningRejectedError,
    NoModelError,
    NotEnoughHistoryError,
    SolverError,
    StaleTemperatureError,
    UnexpectedError,
)
from service.cycle.inputs import INITIAL_FIT, CycleInputs, VersionState
from service.cycle.timing import PhaseTimer
from service.timeutil import iso

log = logging.getLogger("bldgctl.cycle")


@dataclass
class NewVersion:
    """A parameter version to append."""

    theta_state: dict[str, float]
    theta_cost: dict[str, float]
    calibration_state: dict[str, Any]
    losses: dict[str, Any]
    identifiability: dict[str, Any] | None
    reason: str
    learned_until_ts: int | None


@dataclass
class Decision:
    """What one cycle decided; ``plan`` is None exactly when ``error`` is set."""

    base_version: int | None
    new_version: NewVersion | None = None
    watermark_ts: int | None = None
    rejections: int | None = None
    calibrated: bool = False
    x_c: NDArray[np.float64] | None = None
    u_kw: NDArray[np.float64] | None = None
    error: CycleError | None = None
    learning: dict[str, Any] = field(default_factory=dict)
    # Work in progress, turned into new_version at the end.
    model: agent.AgentModel | None = None
    changed: list[str] = field(default_factory=list)
    new_identifiability: dict[str, Any] | None = None


def _model(v: VersionState) -> agent.AgentModel:
    assert v.theta_cost is not None
    params = ThermalParams.from_dicts([v.theta_state])
    cost = CostParams.from_dicts([v.theta_cost])
    state = None
    if v.calibration_state is not None:
        try:
            state = CalibrationState.from_json([v.calibration_state])
        except LearningError:
            log.warning("malformed calibration state of version %d: restarting it", v.version)
    # A θ_cost set by hand since the state was saved wins over the state's.
    if state is None or not torch.allclose(state.cost.stack(), cost.stack(), rtol=1e-9):
        state = CalibrationState.start(cost)
    return agent.AgentModel(params=params, calibration=state)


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
    _finish_version(inputs, d)
    if d.error is not None:
        log.info("%s %s: fallback: %s", inputs.building_id, iso(inputs.hour_ts), d.error)
    return d


def _history(inputs: CycleInputs) -> tuple[Any, torch.Tensor, torch.Tensor]:
    data = agent.data_from_series(inputs.history)
    target = torch.as_tensor(inputs.history_target_c, dtype=torch.float64)[None]
    u_max = torch.tensor([inputs.u_max_kw], dtype=torch.float64)
    return data, target, u_max


def _learn_and_plan(
    inputs: CycleInputs,
    cfg: agent.AgentConfig,
    timer: PhaseTimer,
    d: Decision,
    min_history_h: int,
    online_window_h: int,
) -> None:
    v = inputs.version
    weights = RewardWeights(*inputs.weights)
    last_hour = inputs.hour_ts - HOUR_S
    just_fitted = False
    if not inputs.fitted:
        covered = inputs.covered_hours
        if covered >= min_history_h:
            with timer.phase("fit"):
                _initial_fit(inputs, cfg, d, weights)
            just_fitted = True
        elif v is not None and v.theta_cost is not None:
            d.model = _model(v)
            d.learning["initial_fit"] = f"waiting: {covered} of {min_history_h} hours covered"
        else:
            raise NotEnoughHistoryError(
                f"not enough history for the first fit: {covered} of {min_history_h} hours "
                "covered, and no parameters were given"
            )
    else:
        if v is None or v.theta_cost is None:
            raise NoModelError("no model: no parameter version was learned before this hour")
        d.model = _model(v)
        if inputs.new_hours:
            with timer.phase("learn"):
                _online_update(inputs, cfg, d, online_window_h, last_hour)
        elif inputs.rejections >= cfg.max_rejections:
            raise LearningRejectedError(
                f"learning was rejected {inputs.rejections} times in a row while the model "
                "predicts the house poorly"
            )
    assert d.model is not None
    if inputs.calibration_mode == "initial" and inputs.needs_calibration and not just_fitted:
        with timer.phase("calibrate"):
            _recalibrate(inputs, cfg, d, weights)
    if isinstance(d.learning.get("online_update"), dict) and d.learning["online_update"].get(
        "fallback"
    ):
        raise LearningRejectedError(d.learning["online_update"]["fallback"])
    if inputs.x0_c is None:
        newest = "none" if inputs.newest_sample_ts is None else iso(inputs.newest_sample_ts)
        raise StaleTemperatureError(
            f"no fresh indoor temperature: none in the {inputs.x0_max_age_s // 60} minutes "
            f"before {iso(inputs.hour_ts)} (newest sample: {newest})"
        )
    fc = inputs.forecast
    if not fc.complete:
        gaps = sum(1 for s in fc.source if s == "missing")
        raise ForecastMissingError(
            f"no forecast and no persistence for {gaps} of {len(fc.source)} hours from "
            f"{iso(inputs.hour_ts)}"
        )

    def row(values: NDArray[np.float64]) -> torch.Tensor:
        return torch.as_tensor(values, dtype=torch.float64)[None]

    u_max = torch.tensor([inputs.u_max_kw], dtype=torch.float64)
    problem = agent.hour_problem(
        torch.tensor([inputs.x0_c], dtype=torch.float64), row(fc.t_out_c), row(fc.q_sol_wm2),
        row(inputs.plan_target_c), u_max,
    )  # fmt: skip
    if inputs.calibration_mode == "online" and inputs.new_hours and not just_fitted:
        with timer.phase("calibrate"):
            _online_calibration(inputs, cfg, d, weights, problem)
    u_init = None
    if inputs.previous_u_kw is not None:
        u_init = torch.as_tensor(inputs.previous_u_kw)[None].clamp(min=0.0)
        u_init = torch.minimum(u_init, u_max[:, None, :])
    with timer.phase("solve"):
        try:
            result = agent.plan(d.model, problem, cfg, u_init=u_init)
        except agent.AgentError as exc:
            raise SolverError(str(exc)) from exc
    d.x_c = result.x_c[0].numpy().copy()
    d.u_kw = result.u_kw[0].numpy().copy()


def _initial_fit(
    inputs: CycleInputs, cfg: agent.AgentConfig, d: Decision, weights: RewardWeights
) -> None:
    data, target, u_max = _history(inputs)
    v = inputs.version
    init = None if v is None else ThermalParams.from_dicts([v.theta_state])
    init_cost = None if v is None or v.theta_cost is None else CostParams.from_dicts([v.theta_cost])
    try:
        fit = agent.initial_fit(data, target, u_max, weights, cfg, init=init, init_cost=init_cost)
    except (agent.AgentError, LearningError) as exc:
        raise FitError(f"the first fit failed: {exc}") from exc
    d.model = fit.model
    d.watermark_ts = inputs.hour_ts - HOUR_S
    d.rejections = 0
    d.calibrated = True
    d.changed.append(INITIAL_FIT)
    d.new_identifiability = {**fit.identifiability[0], "summary": fit.summaries[0]}
    d.learning["initial_fit"] = {**fit.losses[0], "identifiability": fit.summaries[0]}


def _online_update(
    inputs: CycleInputs, cfg: agent.AgentConfig, d: Decision, window_h: int, last_hour: int
) -> None:
    assert d.model is not None
    data, _, _ = _history(inputs)
    window = data.take_hours(max(0, data.hours - window_h), None)
    d.watermark_ts = last_hour
    try:
        upd = agent.update_state(d.model.params, window, torch.tensor([inputs.rejections]), cfg)
    except LearningError as exc:
        d.learning["online_update"] = {"status": "skipped", "reason": str(exc)}
        return
    res = upd.result
    accepted = bool(res.accepted[0])
    status = "accepted" if accepted else "skipped" if bool(upd.skipped[0]) else "rejected"
    info: dict[str, Any] = {
        "status": status,
        "reason": res.reasons[0],
        "loss_before_c2": _finite(res.loss_before[0]),
        "loss_after_c2": _finite(res.loss_after[0]),
        "rejections_in_a_row": int(upd.rejections[0]),
    }
    d.rejections = int(upd.rejections[0])
    if accepted:
        d.model = agent.AgentModel(upd.params, d.model.calibration)
        d.changed.append("online-update")
        ident = identifiability(upd.params, window, bounds=cfg.bounds)
        d.new_identifiability = {**ident.to_json()[0], "summary": ident.summary()}
    if bool(upd.fallback[0]):
        info["fallback"] = (
            f"learning rejected {d.rejections} times in a row while the model predicts the "
            f"last day poorly ({_fmt(res.loss_before[0])} °C² over "
            f"{cfg.rejection_max_mse_c2:g}): {res.reasons[0]}"
        )
    d.learning["online_update"] = info


def _recalibrate(
    inputs: CycleInputs, cfg: agent.AgentConfig, d: Decision, weights: RewardWeights
) -> None:
    assert d.model is not None
    data, target, u_max = _history(inputs)
    try:
        d.model, info = agent.recalibrate(d.model, data, target, u_max, weights, cfg)
    except LearningError as exc:
        d.learning["calibration"] = {"status": "failed, retried next hour", "reason": str(exc)}
        return
    d.calibrated = True
    d.changed.append("recalibration")
    d.learning["calibration"] = {"status": "recalibrated", "weights": list(inputs.weights), **info}


def _online_calibration(
    inputs: CycleInputs,
    cfg: agent.AgentConfig,
    d: Decision,
    weights: RewardWeights,
    problem: Any,
) -> None:
    assert d.model is not None
    try:
        d.model, reward = agent.calibrate_online(d.model, problem, weights, cfg)
    except LearningError as exc:
        d.learning["calibration"] = {"status": "skipped", "reason": str(exc)}
        return
    d.calibrated = d.calibrated or inputs.needs_calibration
    d.changed.append("online-calibration")
    d.learning["calibration"] = {
        "status": "stepped",
        "reward_before_usd": float(reward[0]),
        "theta_cost": d.model.cost.to_dicts()[0],
    }


def _finish_version(inputs: CycleInputs, d: Decision) -> None:
    """Turn what changed into the parameter version to append."""
    if not d.changed or d.model is None:
        return
    v = inputs.version
    learned = d.watermark_ts
    if learned is None and v is not None:
        learned = v.learned_until_ts
    losses: dict[str, Any] = {k: d.learning[k] for k in d.learning if k != "initial_fit"}
    if INITIAL_FIT in d.changed:
        losses = {k: val for k, val in d.learning["initial_fit"].items() if k != "identifiability"}
    if v is not None:
        losses["base_version"] = v.version
    d.new_version = NewVersion(
        theta_state=d.model.params.to_dicts()[0],
        theta_cost=d.model.cost.to_dicts()[0],
        calibration_state=d.model.calibration.to_json()[0],
        losses=losses,
        identifiability=d.new_identifiability or (None if v is None else v.identifiability),
        reason="+".join(d.changed),
        learned_until_ts=learned,
    )


def _finite(value: torch.Tensor) -> float | None:
    number = float(value)
    return number if np.isfinite(number) else None


def _fmt(value: torch.Tensor) -> str:
    number = float(value)
    return f"{number:.3g}" if np.isfinite(number) else "nothing"
