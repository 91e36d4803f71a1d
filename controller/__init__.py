"""bldgctl's pure control library: 2R1C model, differentiable MPC, reward, learning.

It never imports the service, fastapi or sqlalchemy: the service depends on it, never
the reverse.
"""

from controller.cop import ConstantCop, StaffellCop
from controller.losses import ImitationLoss, imitation_loss
from controller.model import LinearDynamics, discretise, rollout, simulate_hours
from controller.mpc import MpcConvergenceError, MpcSolution, mpc_plan, solve_tracking_qp
from controller.params import (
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
from controller.reward import reward_eq7

__version__ = "0.1.0"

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
