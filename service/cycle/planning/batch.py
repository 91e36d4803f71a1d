"""Steps 2–7 of the cycle for many buildings: the same decisions as
:func:`service.cycle.planning.compute.compute`, with the expensive steps batched.

A building in steady state (fitted, a usable θ_cost, no recalibration due) is learned,
calibrated and planned together with the others: its per-building pieces come from the
single-building cycle's own functions (:func:`~service.cycle.planning.learn.model_of`,
:func:`~service.cycle.planning.learn.online_window`,
:func:`~service.cycle.planning.compute.check_plannable`,
:func:`~service.cycle.planning.compute.plan_problem`,
:func:`~service.cycle.planning.compute.warm_start_u`), are stacked along the building dimension
(:func:`~service.cycle.planning.stacking.stack`), and one call of
:func:`controller.agent.hourly.update_state`,
:func:`~controller.agent.hourly.calibrate_online` (per group of equal prices, which the Eq. 7
reward shares) and
:func:`~controller.agent.hourly.plan` (per group with and without a warm start) serves them all;
the results are recorded per building by :mod:`service.cycle.planning.learn`'s recorders. The
solver and the online update treat the rows of a batch independently, so a building's
plan does not depend on which others share its batch.

Isolation: a building whose step raises gets its fallback reason and leaves the batch;
when a batched call fails as a whole, its buildings are redone one by one, so one bad
building never costs another its plan. The rarer steps (first fit, recalibration, the
waiting and no-model cases) run per building through
:func:`~service.cycle.planning.compute.compute`.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from functools import partial
from typing import Any

import torch

from controller.agent import hourly as agent
from controller.learning import LearningError, PlanningProblems, identifiability
from controller.units import HOUR_S
from service.core.timeutil import iso
from service.cycle.errors import CycleError, LearningRejectedError, SolverError, UnexpectedError
from service.cycle.hour_inputs import CycleInputs, reward_weights_of
from service.cycle.planning import learn, model_structure
from service.cycle.planning.compute import (
    check_plannable,
    compute,
    plan_problem,
    record_plan,
    warm_start_u,
)
from service.cycle.planning.decision import Decision, finish_version
from service.cycle.planning.stacking import stack, take
from service.cycle.timing import PhaseTimer

log = logging.getLogger("bldgctl.cycle")


@dataclass
class _Work:
    """One steady-state building on its way through the batched steps."""

    inputs: CycleInputs
    d: Decision
    problem: PlanningProblems | None = None

    @property
    def alive(self) -> bool:
        return self.d.error is None

    @property
    def model(self) -> agent.AgentModel:
        assert self.d.model is not None
        return self.d.model

    @property
    def hour_problem(self) -> PlanningProblems:
        assert self.problem is not None
        return self.problem


def steady(inputs: CycleInputs) -> bool:
    """Whether the building takes the batched path (else :func:`compute`, per building)."""
    v = inputs.version
    recalibrate = inputs.calibration_mode == "initial" and inputs.needs_calibration
    return inputs.fitted and v is not None and v.theta_cost is not None and not recalibrate


def _guard(w: _Work, step: Callable[[], None]) -> None:
    # The isolation of compute(): a building's failure ends its batch, never another's.
    try:
        step()
    except CycleError as exc:
        w.d.error = exc
    except Exception as exc:
        log.exception("cycle of %s at %s failed", w.inputs.building_id, iso(w.inputs.hour_ts))
        w.d.error = UnexpectedError(f"internal error ({type(exc).__name__}); see the daemon log")


def _groups(works: list[_Work], key: Callable[[_Work], Hashable]) -> list[list[_Work]]:
    out: dict[Hashable, list[_Work]] = defaultdict(list)
    for w in works:
        out[key(w)].append(w)
    return list(out.values())


def compute_many(
    inputs: list[CycleInputs],
    cfg: agent.AgentConfig,
    timer: PhaseTimer,
    *,
    min_history_h: int,
    online_window_h: int,
) -> list[Decision]:
    """One decision per building of ``inputs``, in order (see the module docstring)."""
    decisions: list[Decision | None] = [None] * len(inputs)
    works: list[_Work] = []
    for i, inp in enumerate(inputs):
        if steady(inp):
            assert inp.version is not None
            w = _Work(inp, Decision(base_version=inp.version.version))
            decisions[i] = w.d
            works.append(w)
        else:
            decisions[i] = compute(
                inp, cfg, timer, min_history_h=min_history_h, online_window_h=online_window_h
            )
    if works:
        _steady_batch(works, cfg, timer, online_window_h)
    for w in works:
        finish_version(w.inputs, w.d)
        if w.d.error is not None:
            log.warning(
                "%s %s: fallback: %s", w.inputs.building_id, iso(w.inputs.hour_ts), w.d.error
            )
    out = [d for d in decisions if d is not None]
    assert len(out) == len(inputs)
    return out


def _steady_batch(
    works: list[_Work], cfg: agent.AgentConfig, timer: PhaseTimer, window_h: int
) -> None:
    for w in works:
        assert w.inputs.version is not None
        version = w.inputs.version

        def start(w: _Work = w, v: Any = version) -> None:
            w.d.model = learn.model_of(v)
            model_structure.start(w.d, v)

        _guard(w, start)
    learners = [w for w in works if w.alive and w.inputs.new_hours]
    for w in works:
        if w.alive and not w.inputs.new_hours and w.inputs.rejections >= cfg.max_rejections:
            w.d.error = LearningRejectedError(
                f"learning was rejected {w.inputs.rejections} times in a row while the model "
                "predicts the house poorly"
            )
    with timer.phase("learn"):
        _learn(learners, cfg, window_h)
    for w in works:
        update = w.d.learning.get("online_update")
        if w.alive and isinstance(update, dict) and update.get("fallback"):
            # Re-identify before falling back (controller.agent.recovery).
            _guard(w, partial(model_structure.recover, w.inputs, cfg, w.d))
        if w.alive and isinstance(update, dict) and update.get("fallback"):
            w.d.error = LearningRejectedError(update["fallback"])

        def problem(w: _Work = w) -> None:
            check_plannable(w.inputs)
            w.problem = plan_problem(w.inputs)

        if w.alive:
            _guard(w, problem)
    calibrating = [
        w for w in works if w.alive and w.inputs.calibration_mode == "online" and w.inputs.new_hours
    ]
    with timer.phase("calibrate"):
        for group in _groups(calibrating, lambda w: reward_weights_of(w.inputs)):
            _calibrate(group, cfg)
    with timer.phase("solve"):
        alive = [w for w in works if w.alive and not model_structure.is_two_node(w.d)]
        for group in _groups(alive, lambda w: w.inputs.previous_u_kw is None):
            _solve(group, cfg)
        two_node = [w for w in works if w.alive and model_structure.is_two_node(w.d)]
        for group in _groups(two_node, _two_node_key):
            _solve(group, cfg, _plan_two_node)


def _two_node_key(w: _Work) -> Hashable:
    return (w.inputs.previous_u_kw is None, model_structure.history_hours(w.inputs))


def _learn(works: list[_Work], cfg: agent.AgentConfig, window_h: int) -> None:
    windows: dict[int, Any] = {}
    for w in works:
        w.d.watermark_ts = w.inputs.hour_ts - HOUR_S

        def window(w: _Work = w) -> None:
            windows[id(w)] = learn.online_window(w.inputs, window_h)

        _guard(w, window)
    ready = [w for w in works if w.alive and not model_structure.is_two_node(w.d)]
    two_node = [w for w in works if w.alive and model_structure.is_two_node(w.d)]
    if two_node:
        _learn_two_node(two_node, cfg, window_h)
    for group in _groups(ready, lambda w: int(windows[id(w)].hours)):
        data = stack([windows[id(w)] for w in group])
        rejections = torch.tensor([w.inputs.rejections for w in group])
        try:
            params = stack([w.model.params for w in group])
            upd = agent.update_state(params, data, rejections, cfg)
        except Exception:
            log.warning("batched online update of %d buildings failed: one by one", len(group))
            for w in group:

                def single(w: _Work = w) -> None:
                    try:
                        learn.online_update(w.inputs, cfg, w.d, window_h, w.d.watermark_ts or 0)
                    except LearningError as exc:
                        learn.update_skipped(w.inputs, w.d, exc)

                _guard(w, single)
            continue
        accepted = [j for j in range(len(group)) if bool(upd.result.accepted[j])]
        idents: dict[int, dict[str, Any]] = {}
        if accepted:
            found = identifiability(
                take(upd.params, accepted), take(data, accepted), bounds=cfg.bounds
            )
            rows = found.to_json()
            idents = {j: {**rows[k], "summary": found.summary(k)} for k, j in enumerate(accepted)}
        for j, w in enumerate(group):
            _guard(w, partial(learn.record_update, cfg, w.d, upd, j, idents.get(j)))


def _learn_two_node(works: list[_Work], cfg: agent.AgentConfig, window_h: int) -> None:
    """Two-node buildings (service.cycle.model_structure), batched by history length."""
    hours: dict[int, int] = {}
    for w in works:

        def length(w: _Work = w) -> None:
            hours[id(w)] = model_structure.history_hours(w.inputs)

        _guard(w, length)
    ready = [w for w in works if w.alive]
    for group in _groups(ready, lambda w: hours[id(w)]):
        items = [(w.inputs, w.d) for w in group]
        try:
            model_structure.learn_two_node_many(items, cfg, window_h, group[0].d.watermark_ts or 0)
        except Exception:
            log.warning("batched two-node learning of %d buildings failed: one by one", len(group))
            for w in group:
                last = w.d.watermark_ts or 0
                _guard(
                    w, partial(model_structure.learn_two_node, w.inputs, cfg, w.d, window_h, last)
                )


def _calibrate(group: list[_Work], cfg: agent.AgentConfig) -> None:
    weights = reward_weights_of(group[0].inputs)
    try:
        model = stack([w.model for w in group])
        problem = stack([w.hour_problem for w in group])
        stepped, reward = agent.calibrate_online(model, problem, weights, cfg)
    except Exception:
        log.warning("batched calibration of %d buildings failed: one by one", len(group))
        for w in group:
            assert w.problem is not None
            p = w.problem

            def single(w: _Work = w, p: PlanningProblems = p) -> None:
                learn.online_calibration(w.inputs, cfg, w.d, weights, p)

            _guard(w, single)
        return
    for j, w in enumerate(group):

        def record(j: int = j, w: _Work = w) -> None:
            learn.record_calibration(w.inputs, w.d, take(stepped, [j]), float(reward[j]))

        _guard(w, record)


_Planner = Callable[[list["_Work"], agent.AgentConfig, Any, Any], Any]


def _plan_2r1c(group: list[_Work], cfg: agent.AgentConfig, problem: Any, u_init: Any) -> Any:
    """One batched plan on the buildings' 2R1C models."""
    model = stack([w.model for w in group])
    return agent.plan(model, problem, cfg, u_init=u_init)


def _plan_two_node(group: list[_Work], cfg: agent.AgentConfig, problem: Any, u_init: Any) -> Any:
    """One batched plan of two-node buildings from their state estimates."""
    items = [(w.inputs, w.d) for w in group]
    return model_structure.plan_two_node_many(items, cfg, problem, u_init)


def _solve(group: list[_Work], cfg: agent.AgentConfig, planner: _Planner = _plan_2r1c) -> None:
    """Plan ``group`` in one batch with ``planner``; on a failure, bisect, so the buildings
    that solve keep their plans and the failing ones are found."""
    try:
        problem = stack([w.hour_problem for w in group])
        starts = [warm_start_u(w.inputs) for w in group]
        u_init = None if starts[0] is None else stack(starts)
        result = planner(group, cfg, problem, u_init)
    except Exception as exc:
        if len(group) == 1:
            w = group[0]
            w.d.error = (
                SolverError(str(exc))
                if isinstance(exc, agent.AgentError)
                else UnexpectedError(f"internal error ({type(exc).__name__}); see the daemon log")
            )
            if not isinstance(exc, agent.AgentError):
                log.exception("solve of %s failed", w.inputs.building_id)
            return
        half = len(group) // 2
        _solve(group[:half], cfg, planner)
        _solve(group[half:], cfg, planner)
        return
    for j, w in enumerate(group):
        record_plan(w.d, result, j)


__all__ = ["compute_many", "steady"]
