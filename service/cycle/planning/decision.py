"""What one cycle decided: the version to append, the building's new state, the plan."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.agent import hourly as agent
from service.cycle.errors import CycleError
from service.cycle.hour_inputs import INITIAL_FIT, CycleInputs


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
    # The model structure (service.cycle.model_structure); C_m goes into theta_state.
    structure: dict[str, Any] | None = None


def finish_version(inputs: CycleInputs, d: Decision) -> None:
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
    if "model" in d.learning:  # the structure (service.cycle.model_structure)
        losses["model"] = d.learning["model"]
    if v is not None:
        losses["base_version"] = v.version
    theta_state = d.model.params.to_dicts()[0]
    c_m = None if d.structure is None else d.structure.get("C_m")
    if c_m:
        theta_state["C_m"] = float(c_m)
    d.new_version = NewVersion(
        theta_state=theta_state,
        theta_cost=d.model.cost.to_dicts()[0],
        calibration_state=d.model.calibration.to_json()[0],
        losses=losses,
        identifiability=d.new_identifiability or (None if v is None else v.identifiability),
        reason="+".join(d.changed),
        learned_until_ts=learned,
    )
