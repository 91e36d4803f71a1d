"""A simulated house described by a JSON file: true θ_state, equipment and simulator options.

Derivations and details: docs/simulation.md, "Simulated houses".
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from controller.agent.comfort_floor import DEFAULT_MIN_INDOOR_C
from controller.model.cop import ConstantCop, StaffellCop, cop_from_name
from controller.model.params import COST_NAMES, STATE_NAMES, CostParams, ThermalParams
from controller.model.schedule import ComfortSchedule, ScheduleError

EXAMPLE_HOUSE = "example_house.json"
#: Houses shipped in ``controller/data/``, by the name :func:`load_house` also takes.
SHIPPED_HOUSES: dict[str, str] = {
    "example": EXAMPLE_HOUSE,
    "two-node": "two_node_house.json",
    "heavy-two-node": "heavy_two_node_house.json",
}
_TOP_KEYS = frozenset(
    {"name", "description", "theta_state", "p_hp_max_kw", "p_bh_max_kw", "cop", "simulator"}
    | {"theta_cost", "schedule", "min_indoor_c"}
)
_SIM_KEYS = frozenset({"sensor_noise_std_c", "internal_gains_kw", "C_m", "seed"})


class HouseError(ValueError):
    """A house file that is missing, malformed, or physically impossible; names the field."""


@dataclass(frozen=True)
class SimulatorOptions:
    """How the simulated house departs from the controller's idealised model.

    Attributes
    ----------
    sensor_noise_std_c:
        Standard deviation (°C) of white Gaussian noise on the reported indoor temperature.
    internal_gains_kw:
        24 unmodelled internal heat gains (kW) into the air node, by local hour of day.
    C_m:
        Capacitance (kWh/°C) of a second, time-varying thermal-mass node; ``None`` keeps
        T_m constant as in the controller's 2R1C model.
    seed:
        Seed of the sensor-noise generator.
    """

    sensor_noise_std_c: float = 0.0
    internal_gains_kw: tuple[float, ...] = (0.0,) * 24
    C_m: float | None = None
    seed: int = 0


@dataclass(frozen=True)
class House:
    """One simulated house: the ground truth the simulator, oracle and KPIs share."""

    name: str
    theta_state: dict[str, float]
    p_hp_max_kw: float
    p_bh_max_kw: float
    cop_config: dict[str, Any] = field(default_factory=lambda: {"model": "staffell"})
    simulator: SimulatorOptions = field(default_factory=SimulatorOptions)
    theta_cost: dict[str, float] | None = None
    schedule: ComfortSchedule = field(default_factory=ComfortSchedule.day_night)
    min_indoor_c: float = DEFAULT_MIN_INDOOR_C  # comfort floor of the MPC controllers, °C

    def thermal_params(self) -> ThermalParams:
        """θ_state as a batch of one."""
        return ThermalParams.from_dicts([self.theta_state])

    def cost_params(self) -> CostParams | None:
        """θ_cost as a batch of one, or ``None`` when the file gives none."""
        return None if self.theta_cost is None else CostParams.from_dicts([self.theta_cost])

    def cop(self) -> StaffellCop | ConstantCop:
        """The COP model named in the file."""
        options = {k: float(v) for k, v in self.cop_config.items() if k != "model"}
        return cop_from_name(str(self.cop_config.get("model", "staffell")), **options)


def _number(value: Any, where: str, *, low: float, high: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise HouseError(f"{where}: must be a finite number, got {value!r}")
    if not low <= float(value) <= high:
        raise HouseError(f"{where}: must lie in [{low:g}, {high:g}], got {value!r}")
    return float(value)


def _positive(value: Any, where: str) -> float:
    number = _number(value, where, low=0.0)
    if number <= 0.0:
        raise HouseError(f"{where}: must be positive, got {value!r}")
    return number


def _theta_state(raw: Any) -> dict[str, float]:
    if not isinstance(raw, Mapping):
        raise HouseError("theta_state: must be an object with keys " + ", ".join(STATE_NAMES))
    for name in sorted(set(STATE_NAMES) - set(raw)):
        raise HouseError(f"theta_state.{name}: missing")
    for name in sorted(set(raw) - set(STATE_NAMES)):
        raise HouseError(f"theta_state.{name}: unknown parameter")
    out = {n: _positive(raw[n], f"theta_state.{n}") for n in ("C", "R_m", "R_out")}
    out["T_m"] = _number(raw["T_m"], "theta_state.T_m", low=-30.0, high=50.0)
    eta = _number(raw["eta"], "theta_state.eta", low=0.0, high=1.05)
    out["eta"] = _positive(eta, "theta_state.eta")
    out["alpha"] = _number(raw["alpha"], "theta_state.alpha", low=0.0)
    return {n: out[n] for n in STATE_NAMES}


def _simulator(raw: Any) -> SimulatorOptions:
    if raw is None:
        return SimulatorOptions()
    if not isinstance(raw, Mapping):
        raise HouseError("simulator: must be an object")
    for key in sorted(set(raw) - _SIM_KEYS):
        raise HouseError(f"simulator.{key}: unknown option; expected {sorted(_SIM_KEYS)}")
    noise = _number(raw.get("sensor_noise_std_c", 0.0), "simulator.sensor_noise_std_c", low=0.0)
    gains_raw = raw.get("internal_gains_kw", 0.0)
    gains_list = gains_raw if isinstance(gains_raw, list) else [gains_raw] * 24
    if len(gains_list) != 24:
        raise HouseError("simulator.internal_gains_kw: give one value or 24 hourly values")
    gains = tuple(
        _number(g, f"simulator.internal_gains_kw[{i}]", low=0.0) for i, g in enumerate(gains_list)
    )
    c_m_raw = raw.get("C_m")
    c_m = None if c_m_raw is None else _positive(c_m_raw, "simulator.C_m")
    seed = raw.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise HouseError(f"simulator.seed: must be a non-negative integer, got {seed!r}")
    return SimulatorOptions(noise, gains, c_m, seed)


def _theta_cost(raw: Any) -> dict[str, float] | None:
    if raw is None:
        return None
    if not isinstance(raw, Mapping) or set(raw) != set(COST_NAMES):
        raise HouseError("theta_cost: must be an object with exactly the keys O, R1, R2")
    return {n: _positive(raw[n], f"theta_cost.{n}") for n in COST_NAMES}


def _cop(raw: Any) -> dict[str, Any]:
    config = {"model": "staffell"} if raw is None else raw
    if not isinstance(config, Mapping):
        raise HouseError("cop: must be an object such as {'model': 'staffell'}")
    options = {
        str(k): _number(v, f"cop.{k}", low=-math.inf) for k, v in config.items() if k != "model"
    }
    try:
        cop = cop_from_name(str(config.get("model", "staffell")), **options)
    except (TypeError, ValueError) as exc:
        raise HouseError(f"cop: {exc}") from exc
    if isinstance(cop, ConstantCop) and not cop.value > 0:
        raise HouseError(f"cop.value: must be positive, got {cop.value!r}")
    return dict(config)


def house_from_dict(raw: Mapping[str, Any], source: str = "house") -> House:
    """Validate a parsed house file; raises :class:`HouseError` naming the bad field."""
    try:
        if not isinstance(raw, Mapping):
            raise HouseError("the file must hold a JSON object")
        for key in sorted(set(raw) - _TOP_KEYS):
            raise HouseError(f"{key}: unknown field; expected {sorted(_TOP_KEYS)}")
        for key in ("theta_state", "p_hp_max_kw", "p_bh_max_kw"):
            if key not in raw:
                raise HouseError(f"{key}: missing")
        try:
            schedule = ComfortSchedule.from_config(raw.get("schedule"))
        except (ScheduleError, TypeError) as exc:
            raise HouseError(f"schedule: {exc}") from exc
        return House(
            name=str(raw.get("name", source)),
            theta_state=_theta_state(raw["theta_state"]),
            p_hp_max_kw=_positive(raw["p_hp_max_kw"], "p_hp_max_kw"),
            p_bh_max_kw=_number(raw["p_bh_max_kw"], "p_bh_max_kw", low=0.0),
            cop_config=_cop(raw.get("cop")),
            simulator=_simulator(raw.get("simulator")),
            theta_cost=_theta_cost(raw.get("theta_cost")),
            schedule=schedule,
            min_indoor_c=_number(
                raw.get("min_indoor_c", DEFAULT_MIN_INDOOR_C), "min_indoor_c", low=-math.inf
            ),
        )
    except HouseError as exc:
        raise HouseError(f"{source}: {exc}") from None


def example_house_path() -> Path:
    """Path of the shipped example house file."""
    return Path(str(resources.files("controller") / "data" / EXAMPLE_HOUSE))


def shipped_house_path(name: str) -> Path:
    """Path of a shipped house (:data:`SHIPPED_HOUSES`) by name."""
    return Path(str(resources.files("controller") / "data" / SHIPPED_HOUSES[name]))


def load_house(path: str | Path | None = None) -> House:
    """Read and validate a house file; ``None`` loads the shipped example house, and a
    name of :data:`SHIPPED_HOUSES` (that is not a file) the shipped house of that name."""
    if path is not None and str(path) in SHIPPED_HOUSES and not Path(path).exists():
        path = shipped_house_path(str(path))
    file = example_house_path() if path is None else Path(path)
    try:
        raw = json.loads(file.read_text(encoding="utf-8"))
    except OSError as exc:
        raise HouseError(f"{file}: cannot read house file ({exc.strerror or exc})") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise HouseError(f"{file}: not valid JSON ({exc})") from exc
    return house_from_dict(raw, str(file))
