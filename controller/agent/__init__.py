"""The hourly learn-and-plan agent, without any I/O, batched over buildings.

The service's cycle and the simulator's learned controllers call the same functions:
:func:`initial_fit`, :func:`update_state`, :func:`hour_problem`, :func:`calibrate_online`
and :func:`plan` (in :mod:`controller.agent.hourly`).
"""

from controller.agent.config import AgentConfig, AgentError, AgentModel
from controller.agent.fit import InitialFit, initial_fit, recalibrate
from controller.agent.hourly import (
    HourPlan,
    StateUpdate,
    calibrate_online,
    hour_problem,
    plan,
    update_state,
)
from controller.agent.problem import HourProblem

__all__ = [
    "AgentConfig",
    "AgentError",
    "AgentModel",
    "HourPlan",
    "HourProblem",
    "InitialFit",
    "StateUpdate",
    "calibrate_online",
    "hour_problem",
    "initial_fit",
    "plan",
    "recalibrate",
    "update_state",
]
