"""Options of the Fig. 1 experiment (:class:`SysIdExperimentConfig`) and its kinds of
parameterisation: a leaf shared by the experiment and its online phase."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

from controller.model.params import ParamBounds

Kind = Literal["unconstrained", "bounded"]
KINDS: tuple[Kind, ...] = ("unconstrained", "bounded")
ProgressCallback = Callable[[str, int, int], None]


@dataclass(frozen=True)
class SysIdExperimentConfig:
    """Options of :func:`run_sysid_experiment`.

    Attributes
    ----------
    start_day:
        Day of the year (1 = 1 January) on whose 00:00 the online phase starts; the
        history covers the ``history_days`` days before it (wrapping into December).
    history_days, online_days:
        Length of the thermostat history and of the online phase, days.
    seeds:
        Number of randomly initialised conditions.
    seed:
        Seed of the random starts and of the exploration noise.
    window_h, rollout_h, steps_per_hour, lr:
        Online learning: the most recent ``window_h`` transitions, rolled out in windows
        of ``rollout_h``, ``steps_per_hour`` Adam steps of rate ``lr`` (raw units: logits
        for the bounded parameterisation, physical units for the unconstrained one).
    imitation_epochs, imitation_lam:
        Adam epochs and λ of Eq. 6 for the imitation agent.
    explore_sigma_kw, explore_half_life_h:
        Initial standard deviation (heat pump, backup) and half-life of the exploration
        noise.
    noise_c:
        Standard deviation of Gaussian sensor noise on the measured indoor temperature.
    bounds:
        The physical bounds (the bounded parameterisation's box and the check).
    """

    start_day: int = 11
    history_days: int = 14
    online_days: int = 14
    seeds: int = 5
    seed: int = 0
    window_h: int = 48
    rollout_h: int = 24
    steps_per_hour: int = 5
    lr: float = 0.05
    imitation_epochs: int = 30
    imitation_lam: float = 1.0
    explore_sigma_kw: tuple[float, float] = (1.0, 1.0)
    explore_half_life_h: float = 72.0
    noise_c: float = 0.0
    bounds: ParamBounds = field(default_factory=ParamBounds)

    def __post_init__(self) -> None:
        if self.history_days < 2 or self.online_days < 1 or self.seeds < 0:
            raise ValueError("history_days ≥ 2, online_days ≥ 1 and seeds ≥ 0 are required")
        if self.window_h < 2 or self.rollout_h < 1 or self.steps_per_hour < 0:
            raise ValueError("window_h ≥ 2, rollout_h ≥ 1 and steps_per_hour ≥ 0 are required")
        if not self.lr > 0 or self.noise_c < 0:
            raise ValueError("lr > 0 and noise_c ≥ 0 are required")
