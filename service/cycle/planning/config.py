"""The agent's options from the daemon's settings (``BLDGCTL_CYCLE_*``)."""

from __future__ import annotations

from controller.agent.hourly import AgentConfig
from controller.learning import (
    ImitationConfig,
    InitialCalibrationConfig,
    OnlineConfig,
    SysIdConfig,
)
from service.core.settings import Settings


def agent_config(settings: Settings) -> AgentConfig:
    """An :class:`~controller.agent.hourly.AgentConfig` sized by the settings."""
    return AgentConfig(
        sysid=SysIdConfig(optimizer="lm", epochs=settings.cycle.sysid_iter),
        sysid_starts=settings.cycle.sysid_starts,
        imitation=ImitationConfig(epochs=settings.cycle.imitation_epochs),
        online=OnlineConfig(steps=settings.cycle.online_steps),
        calibration=InitialCalibrationConfig(max_iter=settings.cycle.calibration_iter),
        calibration_windows=settings.cycle.calibration_windows,
        max_rejections=settings.cycle.max_rejections,
        rejection_max_mse_c2=settings.cycle.rejection_max_mse_c2,
    )
