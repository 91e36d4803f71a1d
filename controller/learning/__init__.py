"""Learning for bldgctl: system identification, online updates with a guard,
identifiability, exploration, imitation learning and cost calibration.

Every routine is batched over buildings (first dimension B) and raises
:class:`LearningError` for input it cannot use.
"""

from controller.learning.calibration import (
    InitialCalibrationConfig,
    InitialCalibrationResult,
    OnlineCalibrationStep,
    initial_calibration,
    online_calibration_step,
)
from controller.learning.cost_optimizer import AdamSettings, CalibrationState
from controller.learning.data import HourlyData
from controller.learning.errors import LearningError
from controller.learning.exploration import Exploration
from controller.learning.identifiability import Identifiability, identifiability, summarise
from controller.learning.imitation import ImitationConfig, ImitationResult, imitate
from controller.learning.online import OnlineConfig, OnlineResult, online_update
from controller.learning.planning import RewardWeights, initial_cost_guess, plan_and_reward
from controller.learning.problems import PlanningProblems
from controller.learning.state_loss import Prediction, predict, state_loss
from controller.learning.sysid import SysIdConfig, SysIdResult, fit_state, fit_state_multistart
from controller.learning.windows import Windows, cut_windows

__all__ = [
    "AdamSettings",
    "CalibrationState",
    "Exploration",
    "HourlyData",
    "Identifiability",
    "ImitationConfig",
    "ImitationResult",
    "InitialCalibrationConfig",
    "InitialCalibrationResult",
    "LearningError",
    "OnlineCalibrationStep",
    "OnlineConfig",
    "OnlineResult",
    "PlanningProblems",
    "Prediction",
    "RewardWeights",
    "SysIdConfig",
    "SysIdResult",
    "Windows",
    "cut_windows",
    "fit_state",
    "fit_state_multistart",
    "identifiability",
    "imitate",
    "initial_calibration",
    "initial_cost_guess",
    "online_calibration_step",
    "online_update",
    "plan_and_reward",
    "predict",
    "state_loss",
    "summarise",
]
