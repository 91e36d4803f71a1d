"""bldgctl's pure control library: 2R1C model, differentiable MPC, reward, learning.

It never imports the service, fastapi or sqlalchemy: the service depends on it, never
the reverse.
"""

from controller.cop import ConstantCop, StaffellCop
from controller.model import LinearDynamics, discretise, rollout, simulate_hours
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

__version__ = "0.1.0"

__all__ = [
    "COST_NAMES",
    "STATE_NAMES",
    "STATE_UNITS",
    "BoundedParameterisation",
    "ConstantCop",
    "CostParams",
    "LinearDynamics",
    "ParamBounds",
    "ParameterError",
    "StaffellCop",
    "ThermalParams",
    "UnconstrainedParameterisation",
    "__version__",
    "discretise",
    "parameterisation",
    "rollout",
    "simulate_hours",
]
