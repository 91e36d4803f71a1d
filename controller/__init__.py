"""bldgctl's pure control library: 2R1C model, differentiable MPC, reward, learning.

Layers, each importing only those before it: ``solver`` < ``model`` < ``mpc`` <
``learning`` < ``agent``; ``sim`` and ``experiments`` sit on their own branch above the
agent and no library layer imports them. It never imports the service, fastapi or
sqlalchemy. The names below load on first use, so ``import controller`` stays cheap (no
torch until a name that needs it is touched).
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    "ImitationLoss": "controller.losses",
    "imitation_loss": "controller.losses",
    "ConstantCop": "controller.model.cop",
    "StaffellCop": "controller.model.cop",
    "COST_NAMES": "controller.model.params",
    "STATE_NAMES": "controller.model.params",
    "STATE_UNITS": "controller.model.params",
    "BoundedParameterisation": "controller.model.params",
    "CostParams": "controller.model.params",
    "ParamBounds": "controller.model.params",
    "ParameterError": "controller.model.params",
    "ThermalParams": "controller.model.params",
    "UnconstrainedParameterisation": "controller.model.params",
    "parameterisation": "controller.model.params",
    "LinearDynamics": "controller.model.thermal",
    "discretise": "controller.model.thermal",
    "rollout": "controller.model.thermal",
    "simulate_hours": "controller.model.thermal",
    "MpcConvergenceError": "controller.mpc",
    "MpcSolution": "controller.mpc",
    "mpc_plan": "controller.mpc",
    "solve_tracking_qp": "controller.mpc",
    "reward_eq7": "controller.reward",
}

if TYPE_CHECKING:
    from controller.losses import ImitationLoss, imitation_loss
    from controller.model.cop import ConstantCop, StaffellCop
    from controller.model.params import (
        COST_NAMES,
        STATE_NAMES,
        STATE_UNITS,
        BoundedParameterisation,
        CostParams,
        ParamBounds,
        ParameterError,
        ThermalParams,
        UnconstrainedParameterisation,
        parameterisation,
    )
    from controller.model.thermal import LinearDynamics, discretise, rollout, simulate_hours
    from controller.mpc import MpcConvergenceError, MpcSolution, mpc_plan, solve_tracking_qp
    from controller.reward import reward_eq7


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'controller' has no attribute {name!r}")
    value = getattr(import_module(module), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_EXPORTS])


__all__ = [
    "COST_NAMES",
    "STATE_NAMES",
    "STATE_UNITS",
    "BoundedParameterisation",
    "ConstantCop",
    "CostParams",
    "ImitationLoss",
    "LinearDynamics",
    "MpcConvergenceError",
    "MpcSolution",
    "ParamBounds",
    "ParameterError",
    "StaffellCop",
    "ThermalParams",
    "UnconstrainedParameterisation",
    "__version__",
    "discretise",
    "imitation_loss",
    "mpc_plan",
    "parameterisation",
    "reward_eq7",
    "rollout",
    "simulate_hours",
    "solve_tracking_qp",
]
