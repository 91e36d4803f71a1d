"""The learning steps of the cycle (2–4): first fit, online update, calibration.

Each records what it did in ``Decision.learning`` and what changed in the model; a
learning failure that leaves the last model usable is recorded, not raised.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

from controller.agent import hourly as agent
from controller.learning import (
    CalibrationState,
    HourlyData,
    LearningError,
    PlanningProblems,
    RewardWeights,
    identifiability,
)
from controller.model.params import CostParams, ThermalParams
from controller.units import HOUR_S
from service.cycle.errors import FitError
from service.cycle.hour_inputs import INITIAL_FIT, CycleInputs, VersionState
from service.cycle.planning.decision import Decision

log = logging.getLogger("bldgctl.cycle")


def model_of(v: VersionState) -> agent.AgentModel:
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


def history(inputs: CycleInputs) -> tuple[HourlyData, torch.Tensor, torch.Tensor]:
    data = agent.data_from_series(inputs.history)
    target = torch.as_tensor(inputs.history_target_c, dtype=torch.float64)[None]
    u_max = torch.tensor([inputs.u_max_kw], dtype=torch.float64)
    return data, target, u_max


def initial_fit(
    inputs: CycleInputs, cfg: agent.AgentConfig, d: Decision, weights: RewardWeights
) -> None:
    data, target, u_max = history(inputs)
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


def online_window(inputs: CycleInputs, window_h: int) -> HourlyData:
    """The newest ``window_h`` hours of the history, as learning data (a batch of one)."""
    data, _, _ = history(inputs)
    return data.take_hours(max(0, data.hours - window_h), None)


def online_update(
    inputs: CycleInputs, cfg: agent.AgentConfig, d: Decision, window_h: int, last_hour: int
) -> None:
    assert d.model is not None
    window = online_window(inputs, window_h)
    d.watermark_ts = last_hour
    try:
        upd = agent.update_state(d.model.params, window, torch.tensor([inputs.rejections]), cfg)
    except LearningError as exc:
        update_skipped(inputs, d, exc)
        return
    ident = None
    if bool(upd.result.accepted[0]):
        found = identifiability(upd.params, window, bounds=cfg.bounds)
        ident = {**found.to_json()[0], "summary": found.summary()}
    record_update(cfg, d, upd, 0, ident)


def update_skipped(inputs: CycleInputs, d: Decision, exc: LearningError) -> None:
    """Record an online update that could not run at all (the watermark still moves)."""
    log.warning("%s: online update skipped: %s", inputs.building_id, exc)
    d.learning["online_update"] = {"status": "skipped", "reason": str(exc)}


def record_update(
    cfg: agent.AgentConfig,
    d: Decision,
    upd: agent.StateUpdate,
    b: int,
    ident: dict[str, Any] | None,
) -> None:
    """Apply building ``b`` of a (possibly batched) update to its decision; ``ident`` is
    the identifiability of the accepted parameters (None when not accepted)."""
    assert d.model is not None
    res = upd.result
    accepted = bool(res.accepted[b])
    status = "accepted" if accepted else "skipped" if bool(upd.skipped[b]) else "rejected"
    info: dict[str, Any] = {
        "status": status,
        "reason": res.reasons[b],
        "loss_before_c2": _finite(res.loss_before[b]),
        "loss_after_c2": _finite(res.loss_after[b]),
        "rejections_in_a_row": int(upd.rejections[b]),
        # Heat-pump hours of the window left out as COP anomalies (controller.learning.anomalies).
        "anomalous_hours": 0 if upd.anomalous_hours is None else int(upd.anomalous_hours[b]),
    }
    d.rejections = int(upd.rejections[b])
    if accepted:
        params = ThermalParams.from_tensor(upd.params.stack()[b : b + 1])
        d.model = agent.AgentModel(params, d.model.calibration)
        d.changed.append("online-update")
        d.new_identifiability = ident
    if bool(upd.fallback[b]):
        info["fallback"] = (
            f"learning rejected {d.rejections} times in a row while the model predicts the "
            f"last day poorly ({_fmt(res.loss_before[b])} °C² over "
            f"{cfg.rejection_max_mse_c2:g}): {res.reasons[b]}"
        )
    d.learning["online_update"] = info


def recalibrate(
    inputs: CycleInputs, cfg: agent.AgentConfig, d: Decision, weights: RewardWeights
) -> None:
    assert d.model is not None
    data, target, u_max = history(inputs)
    try:
        d.model, info = agent.recalibrate(d.model, data, target, u_max, weights, cfg)
    except LearningError as exc:
        log.warning("%s: recalibration failed, retried next hour: %s", inputs.building_id, exc)
        d.learning["calibration"] = {"status": "failed, retried next hour", "reason": str(exc)}
        return
    d.calibrated = True
    d.changed.append("recalibration")
    d.learning["calibration"] = {"status": "recalibrated", "weights": list(inputs.weights), **info}


def online_calibration(
    inputs: CycleInputs,
    cfg: agent.AgentConfig,
    d: Decision,
    weights: RewardWeights,
    problem: PlanningProblems,
) -> None:
    assert d.model is not None
    try:
        model, reward = agent.calibrate_online(d.model, problem, weights, cfg)
    except LearningError as exc:
        calibration_skipped(inputs, d, exc)
        return
    record_calibration(inputs, d, model, float(reward[0]))


def calibration_skipped(inputs: CycleInputs, d: Decision, exc: LearningError) -> None:
    """Record an online calibration step that could not run."""
    log.warning("%s: calibration step skipped: %s", inputs.building_id, exc)
    d.learning["calibration"] = {"status": "skipped", "reason": str(exc)}


def record_calibration(
    inputs: CycleInputs, d: Decision, model: agent.AgentModel, reward_before_usd: float
) -> None:
    """Apply one building's stepped model (a batch of one) to its decision."""
    d.model = model
    d.calibrated = d.calibrated or inputs.needs_calibration
    d.changed.append("online-calibration")
    d.learning["calibration"] = {
        "status": "stepped",
        "reward_before_usd": reward_before_usd,
        "theta_cost": d.model.cost.to_dicts()[0],
    }


def _finite(value: torch.Tensor) -> float | None:
    number = float(value)
    return number if np.isfinite(number) else None


def _fmt(value: torch.Tensor) -> str:
    number = float(value)
    return f"{number:.3g}" if np.isfinite(number) else "nothing"
