"""The cycle's model structure (2R1C or two-node), state estimate and re-identification.

A two-node building's version keeps C_m (kWh/°C) in ``theta_state`` beside the six 2R1C
parameters, and ``losses["model"]`` records the structure, why it was chosen (the
held-out errors) and the latest state estimate; ``/params`` shows them. Two-node
buildings learn (guard, re-identification) and plan from the filter's estimate, batched by
history length in the batched cycle; any building whose learning asks for the fallback
is re-identified first (:mod:`controller.agent.recovery`).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import torch

from controller.agent import hourly as agent
from controller.agent.estimated_plan import plan_estimated
from controller.agent.recovery import learn_hour, reidentify
from controller.learning import HourlyData, LearningError
from controller.learning.structure import choose_structure
from controller.learning.two_node import TwoNodeError, TwoNodeParams, estimate_now
from controller.model.params import ThermalParams
from service.cycle.hour_inputs import CycleInputs, VersionState
from service.cycle.planning.decision import Decision
from service.cycle.planning.learn import history
from service.cycle.planning.stacking import stack

log = logging.getLogger("bldgctl.cycle")

TWO_NODE = "two-node"


def _observed_history(inputs: CycleInputs) -> HourlyData:
    """The history from its first observed hour on (the hours before any telemetry carry
    nothing, and a filter run through them would start the mass from nowhere)."""
    data, _, _ = history(inputs)
    seen = data.mask[0].nonzero()
    return data if seen.numel() == 0 else data.take_hours(int(seen[0, 0]), None)


def structure_of(v: VersionState | None) -> dict[str, Any]:
    """The stored structure of a version: ``{"structure", "C_m", ...}`` (2R1C when none)."""
    stored = dict((v.model or {}) if v is not None else {})
    c_m = None if v is None else v.theta_state.get("C_m")
    stored["structure"] = TWO_NODE if c_m else "2R1C"
    stored["C_m"] = float(c_m) if c_m else None
    return stored


def start(d: Decision, v: VersionState) -> None:
    """The structure a cycle starts from (that of version ``v``), recorded again so every
    version keeps it."""
    _set(d, structure_of(v))


def is_two_node(d: Decision) -> bool:
    return d.structure is not None and d.structure.get("structure") == TWO_NODE


def params_of(d: Decision) -> TwoNodeParams:
    """The decision's model as two-node parameters (1/C_m = 0 for a 2R1C)."""
    assert d.model is not None
    c_m = None if d.structure is None else d.structure.get("C_m")
    inv = torch.tensor([0.0 if not c_m else 1.0 / float(c_m)], dtype=torch.float64)
    return TwoNodeParams(d.model.params, inv)


def _set(d: Decision, structure: dict[str, Any]) -> None:
    d.structure = structure
    d.learning["model"] = structure


def choose_after_fit(inputs: CycleInputs, cfg: agent.AgentConfig, d: Decision) -> None:
    """After the first fit: choose the structure on the history; a two-node choice
    replaces θ_state by the two-node fit (θ_cost stays)."""
    assert d.model is not None
    data = _observed_history(inputs)
    try:
        choice = choose_structure(data, d.model.params, dt_h=cfg.dt_h)
    except (TwoNodeError, LearningError) as exc:
        _set(d, {"structure": "2R1C", "C_m": None, "reason": f"2R1C: no choice made ({exc})"})
        return
    structure = choice.to_json(0)
    if structure["structure"] == TWO_NODE and bool(cfg.bounds.contains(choice.params.base)[0]):
        d.model = agent.AgentModel(choice.params.base, d.model.calibration)
    else:
        structure = {**structure, "structure": "2R1C", "C_m": None}
    _set(d, structure)


def learn_two_node(
    inputs: CycleInputs, cfg: agent.AgentConfig, d: Decision, window_h: int, last_hour: int
) -> None:
    """A two-node building's hour of learning (:func:`controller.agent.recovery.learn_hour`)."""
    learn_two_node_many([(inputs, d)], cfg, window_h, last_hour)


def learn_two_node_many(
    items: Sequence[tuple[CycleInputs, Decision]],
    cfg: agent.AgentConfig,
    window_h: int,
    last_hour: int,
) -> None:
    """An hour of learning for two-node buildings whose histories have equal lengths, in
    one batch (the rows of a batch are independent)."""
    data = stack([_observed_history(inputs) for inputs, _ in items])
    params = stack([params_of(d) for _, d in items])
    rejections = torch.tensor([inputs.rejections for inputs, _ in items])
    out = learn_hour(params, data, window_h, rejections, cfg)
    asked = 0
    for j, (_, d) in enumerate(items):
        if d.watermark_ts is None:  # the batched cycle has set it already
            d.watermark_ts = last_hour
        d.rejections = int(out.rejections[j])
        info: dict[str, Any] = {
            "status": "re-identified" if bool(out.recovered[j]) else "checked",
            "reason": out.reason[j],
            "rejections_in_a_row": d.rejections,
        }
        if bool(out.fallback[j]):
            info["fallback"] = out.reason[j]
        if bool(out.recovered[j]):
            choice = out.recovery.choice[asked] if out.recovery is not None else {}
            _adopt(d, out.params.select([j]), choice, out.reason[j])
        asked += int(bool(out.recovered[j]) or bool(out.fallback[j]))
        d.learning["online_update"] = info


def _adopt(d: Decision, params: TwoNodeParams, choice: dict[str, Any], reason: str) -> None:
    assert d.model is not None
    base = ThermalParams.from_tensor(params.base.stack()[:1])
    d.model = agent.AgentModel(base, d.model.calibration)
    c_m = params.c_m_kwh_per_c[0]
    _set(d, {**choice, "structure": TWO_NODE if c_m else "2R1C", "C_m": c_m, "reason": reason})
    d.rejections = 0
    d.changed.append("re-identification")


def recover(inputs: CycleInputs, cfg: agent.AgentConfig, d: Decision) -> None:
    """Where the online update asks for the fallback, re-identify on the history first;
    the fallback stays only when that fails, and its reason then says so."""
    info = d.learning.get("online_update")
    if not isinstance(info, dict) or not info.get("fallback") or d.model is None:
        return
    data = _observed_history(inputs)
    try:
        rec = reidentify(data, d.model.params, cfg.rejection_max_mse_c2, dt_h=cfg.dt_h)
    except (TwoNodeError, LearningError) as exc:
        info["fallback"] = f"{info['fallback']}; re-identification failed at the fit: {exc}"
        return
    if bool(rec.recovered[0]):
        info.pop("fallback")
        info["re_identification"] = rec.reason[0]
        _adopt(d, rec.params, rec.choice[0], rec.reason[0])
    else:
        info["fallback"] = f"{info['fallback']}; {rec.reason[0]}"


def plan_two_node(
    inputs: CycleInputs,
    cfg: agent.AgentConfig,
    d: Decision,
    problem: Any,
    u_init: torch.Tensor | None,
) -> agent.HourPlan:
    """Plan from the filter's estimate of the mass temperature and disturbance."""
    return plan_two_node_many([(inputs, d)], cfg, problem, u_init)


def history_hours(inputs: CycleInputs) -> int:
    """Hours of the history a two-node building filters (its batches share this)."""
    return _observed_history(inputs).hours


def plan_two_node_many(
    items: Sequence[tuple[CycleInputs, Decision]],
    cfg: agent.AgentConfig,
    problem: Any,
    u_init: torch.Tensor | None,
) -> agent.HourPlan:
    """One batched plan of two-node buildings with equal history lengths; ``problem`` and
    ``u_init`` are their stacked problems and warm starts, in order."""
    models = []
    for _, d in items:
        assert d.model is not None
        models.append(d.model)
    params = stack([params_of(d) for _, d in items])
    data = stack([_observed_history(inputs) for inputs, _ in items])
    est = estimate_now(params, data, dt_h=cfg.dt_h)
    for j, (_, d) in enumerate(items):
        if d.structure is not None:
            d.structure = {
                **d.structure,
                "t_mass_c": float(est.t_mass_c[j]),
                "t_mass_std_c": float(est.t_mass_std_c[j]),
                "disturbance_kw": float(est.d_kw[j]),
            }
            d.learning["model"] = d.structure
    return plan_estimated(stack(models), params, est, problem, cfg, u_init=u_init)
