"""The building's physics: parameters and their bounds, COP(T_out), the 2R1C model of the
paper (Appendix B.1, Eq. 3–5), its exact discretisation, and the comfort schedule.

Derivations: ``docs/model.md``.
"""

from controller.model.cop import ConstantCop, StaffellCop
from controller.model.params import CostParams, ParamBounds, ParameterError, ThermalParams
from controller.model.schedule import ComfortSchedule
from controller.model.thermal import DEFAULT_COP, CopModel, LinearDynamics, discretise, rollout

__all__ = [
    "DEFAULT_COP",
    "ComfortSchedule",
    "ConstantCop",
    "CopModel",
    "CostParams",
    "LinearDynamics",
    "ParamBounds",
    "ParameterError",
    "StaffellCop",
    "ThermalParams",
    "discretise",
    "rollout",
]
