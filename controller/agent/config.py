"""Options and model of the hourly agent (:mod:`controller.agent.hourly`), shared by its steps."""

from __future__ import annotations

from dataclasses import dataclass, field

from controller import defaults
from controller.learning import (
    AdamSettings,
    CalibrationState,
    ImitationConfig,
    InitialCalibrationConfig,
    OnlineConfig,
    SysIdConfig,
)
from controller.learning.anomalies import THRESHOLD as ANOMALY_THRESHOLD
from controller.model.params import CostParams, ParamBounds, ThermalParams


class AgentError(ValueError):
    """The agent cannot produce a model or a plan; the message says why, in words."""


@dataclass(frozen=True)
class AgentConfig:
    """Options of every agent step (defaults suit a few weeks of hourly history).

    Attributes
    ----------
    sysid, sysid_starts:
        Warm-start system identification (Levenberg–Marquardt) and its number of starts.
    imitation:
        Imitation learning (Eq. 6) options.
    online:
        Hourly θ_state update and its guard.
    calibration, calibration_adam:
        Initial calibration (Eq. 7) options and the Adam settings of online calibration.
    calibration_windows, calibration_stride_h:
        Planning problems of the initial calibration: the most recent ``calibration_windows``
        fully observed 24-hour windows of the history, one every ``calibration_stride_h``.
    max_rejections, rejection_max_mse_c2:
        When a run of guard rejections asks for the fallback (docs/learning.md, "The hourly agent").
    horizon_h, dt_h:
        Planning horizon (steps) and step length (hours).
    anomaly_threshold:
        Robust z-score above which a heat-pump hour's one-step innovation marks it
        anomalous and excludes it from learning
        (:mod:`controller.learning.anomalies`; inf: off).
    """

    sysid: SysIdConfig = field(
        default_factory=lambda: SysIdConfig(optimizer="lm", epochs=defaults.SYSID_LM_ITER)
    )
    sysid_starts: int = defaults.SYSID_STARTS
    imitation: ImitationConfig = field(
        default_factory=lambda: ImitationConfig(epochs=defaults.IMITATION_EPOCHS)
    )
    online: OnlineConfig = field(default_factory=OnlineConfig)
    calibration: InitialCalibrationConfig = field(default_factory=InitialCalibrationConfig)
    calibration_adam: AdamSettings = field(default_factory=AdamSettings)
    calibration_windows: int = defaults.CALIBRATION_WINDOWS
    calibration_stride_h: int = 12
    max_rejections: int = defaults.MAX_REJECTIONS
    rejection_max_mse_c2: float = defaults.REJECTION_MAX_MSE_C2
    horizon_h: int = 24
    dt_h: float = 1.0
    anomaly_threshold: float = ANOMALY_THRESHOLD

    def __post_init__(self) -> None:
        if self.sysid_starts < 1 or self.calibration_windows < 1 or self.calibration_stride_h < 1:
            raise AgentError("sysid_starts, calibration_windows, calibration_stride_h: need ≥ 1")
        if self.max_rejections < 1 or not self.rejection_max_mse_c2 >= 0:
            raise AgentError("max_rejections ≥ 1 and rejection_max_mse_c2 ≥ 0 are required")
        if not self.anomaly_threshold > 0:
            raise AgentError("anomaly_threshold: must be > 0 (inf turns the rule off)")

    @property
    def bounds(self) -> ParamBounds:
        """The physical bounds every published θ_state must lie in."""
        return self.imitation.bounds


@dataclass(frozen=True)
class AgentModel:
    """What the agent plans with, for B buildings: θ_state, θ_cost and the Adam state of
    online calibration (whose ``cost`` is θ_cost)."""

    params: ThermalParams
    calibration: CalibrationState

    @property
    def cost(self) -> CostParams:
        """θ_cost of the B buildings (the calibration state's), each field (B,)."""
        return self.calibration.cost
