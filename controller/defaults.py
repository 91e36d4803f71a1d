"""Default options of the hourly agent, in a module without torch.

:class:`~controller.agent.config.AgentConfig` and the learning options it builds on take
these values, and the daemon's settings (``service.core.settings``, ``BLDGCTL_CYCLE_*``)
default to them without importing the solver: each default is stated here only.
"""

SYSID_LM_ITER = 30
"""Levenberg–Marquardt iterations of the warm-start system identification."""

SYSID_STARTS = 4
"""Multi-starts of the warm-start system identification."""

IMITATION_EPOCHS = 30
"""Full-batch Adam steps of the agent's imitation learning (Eq. 6)."""

ONLINE_STEPS = 5
"""Adam steps of each hourly θ_state update."""

CALIBRATION_MAX_ITER = 200
"""Iteration limit of the initial cost calibration (Eq. 7)."""

CALIBRATION_WINDOWS = 8
"""Fully observed 24-hour history windows the initial calibration plans over."""

MAX_REJECTIONS = 2
"""Run of counted guard rejections after which the agent asks for the fallback."""

REJECTION_MAX_MSE_C2 = 0.5
"""A rejection counts only while the parameters in use predict the held-out day worse
than this (24 h rollout MSE, °C²); 0: every rejection counts."""

__all__ = [
    "CALIBRATION_MAX_ITER",
    "CALIBRATION_WINDOWS",
    "IMITATION_EPOCHS",
    "MAX_REJECTIONS",
    "ONLINE_STEPS",
    "REJECTION_MAX_MSE_C2",
    "SYSID_LM_ITER",
    "SYSID_STARTS",
]
