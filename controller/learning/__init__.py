"""Learning for bldgctl: system identification, online updates with a guard,
identifiability, exploration, imitation learning and cost calibration.

Every routine is batched over buildings (first dimension B) and raises
:class:`LearningError` for input it cannot use.
"""

from controller.learning.data import HourlyData
from controller.learning.errors import LearningError
from controller.learning.exploration import Exploration
from controller.learning.identifiability import Identifiability, identifiability, summarise
from controller.learning.online import OnlineConfig, OnlineResult, online_update
from controller.learning.state_loss import Prediction, predict, state_loss
from controller.learning.sysid import SysIdConfig, SysIdResult, fit_state

__all__ = [
    "Exploration",
    "HourlyData",
    "Identifiability",
    "LearningError",
    "OnlineConfig",
    "OnlineResult",
    "Prediction",
    "SysIdConfig",
    "SysIdResult",
    "fit_state",
    "identifiability",
    "online_update",
    "predict",
    "state_loss",
    "summarise",
]
