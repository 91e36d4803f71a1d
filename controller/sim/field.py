"""Field conditions for simulated runs: the faults a real house, sensor and gateway add.

Each fault is a small, seeded, reusable component; :class:`FieldConditions` bundles them
with the gateway mode, and :class:`FieldEnvironment` carries them through
:func:`controller.sim.closed_loop.run_closed_loop` (in-process runs) and
:class:`service.demo.house.SimulatedHouse` / :mod:`service.demo.gateway_loop` (runs
through the API), so both paths apply the same faults: :class:`ForecastErrors` (growing
with the lead time), :class:`SensorFaults` (noise and rounding), :class:`LostSamples`,
:class:`GatewayOutages` (the gateway runs its fallback schedule meanwhile), and a ``power``
or ``setpoint`` gateway (the house's PI thermostat follows the setpoint that
:func:`controller.setpoint.hour_setpoint` derives from the plan). The defaults are the
magnitudes of issue #17.

Derivations and details: docs/simulation.md, "Field conditions".
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray

from controller.setpoint import HourSetpoint, SetpointConfig, hour_setpoint
from controller.sim.closed_loop import Environment, HourlyForecast, Observation
from controller.sim.thermostat import ThermostatConfig, ThermostatController

if TYPE_CHECKING:
    from controller.sim.closed_loop import Controller
    from controller.sim.simulator import HouseSimulator

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
GatewayMode = Literal["power", "setpoint"]
GATEWAY_MODES: tuple[GatewayMode, ...] = ("power", "setpoint")
FAULTS = ("forecast", "sensor", "lost", "outages")
_STEPS_PER_H = 12
_MASK63 = (1 << 63) - 1
GHI_MAX_WM2 = 1361.0  # the solar constant: no forecast irradiance lies above it


def _stream(seed: int, kind: int, *keys: float) -> np.random.Generator:
    """A generator keyed by the seed, the fault kind and clock keys (hours, whole 5-min
    steps), so a draw depends on *when* it is made, never on how many came before."""
    parts = [int(seed) & _MASK63, kind] + [round(k * _STEPS_PER_H) & _MASK63 for k in keys]
    return np.random.default_rng(parts)


@dataclass(frozen=True)
class ForecastErrors:
    """Forecast errors that grow with the lead time (docs/simulation.md, "Field conditions").

    Attributes
    ----------
    t_out_sigma_1h_c, t_out_sigma_24h_c:
        Standard deviation of the outdoor-temperature error at 1 h and 24 h lead, °C
        (linear in the lead between and beyond).
    t_out_lead_corr:
        Correlation of the standardised error from one lead hour to the next.
    ghi_log_sigma:
        Standard deviation of the log of each day's irradiance factor.
    seed:
        Seed of the draws.
    """

    t_out_sigma_1h_c: float = 0.6
    t_out_sigma_24h_c: float = 2.5
    t_out_lead_corr: float = 0.9
    ghi_log_sigma: float = 0.35
    seed: int = 0

    def __post_init__(self) -> None:
        if min(self.t_out_sigma_1h_c, self.t_out_sigma_24h_c, self.ghi_log_sigma) < 0:
            raise ValueError("forecast error magnitudes must be ≥ 0")
        if not -1.0 < self.t_out_lead_corr < 1.0:
            raise ValueError("t_out_lead_corr must lie in (-1, 1)")

    def t_out_sigma_c(self, lead_h: FloatArray) -> FloatArray:
        """σ(L) (°C) at leads ``lead_h`` (hours, ≥ 1)."""
        lead = np.maximum(np.asarray(lead_h, dtype=float), 1.0)
        slope = (self.t_out_sigma_24h_c - self.t_out_sigma_1h_c) / 23.0
        return np.maximum(self.t_out_sigma_1h_c + slope * (lead - 1.0), 0.0)

    def draw(self, issue_h: float, hours: int) -> tuple[FloatArray, FloatArray]:
        """(H,) additive outdoor-temperature errors (°C) and (H,) irradiance factors of
        the forecast issued at clock time ``issue_h`` for hours ``issue_h + k``."""
        rng = _stream(self.seed, 1, issue_h)
        eps = rng.standard_normal(hours)
        z = np.empty(hours)
        rho = self.t_out_lead_corr
        for k in range(hours):
            z[k] = eps[0] if k == 0 else rho * z[k - 1] + math.sqrt(1 - rho * rho) * eps[k]
        dt_out = self.t_out_sigma_c(np.arange(1, hours + 1, dtype=float)) * z
        day = np.floor((issue_h + np.arange(hours)) / 24.0 + 1e-9)
        day -= day[0] if hours else 0.0
        s = self.ghi_log_sigma
        zeta = rng.standard_normal(int(day.max()) + 1 if hours else 0)
        factor = np.exp(s * zeta[day.astype(int)] - 0.5 * s * s)
        return dt_out, factor

    def apply(self, issue_h: float, forecast: HourlyForecast) -> HourlyForecast:
        """``forecast`` (issued at ``issue_h``) with the errors of :meth:`draw`."""
        dt_out, factor = self.draw(issue_h, int(forecast.t_out_c.shape[0]))
        q_sol = self.irradiance(forecast.q_sol_wm2, factor)
        return replace(forecast, t_out_c=forecast.t_out_c + dt_out, q_sol_wm2=q_sol)

    @staticmethod
    def irradiance(q_sol_wm2: FloatArray, factor: FloatArray) -> FloatArray:
        """Forecast irradiance (W/m²): the true one times the factor, at most the solar
        constant."""
        return np.minimum(np.asarray(q_sol_wm2, dtype=float) * factor, GHI_MAX_WM2)


@dataclass(frozen=True)
class SensorFaults:
    """A noisy indoor sensor with a finite resolution (docs/simulation.md, "Field conditions").

    Attributes
    ----------
    noise_std_c:
        Standard deviation of the white noise on the reading, °C.
    resolution_c:
        The reading is rounded to multiples of this, °C (0: not rounded).
    seed:
        Seed of the noise.
    """

    noise_std_c: float = 0.15
    resolution_c: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        if self.noise_std_c < 0 or self.resolution_c < 0:
            raise ValueError("noise_std_c and resolution_c must be ≥ 0")

    def noise_c(self, batch: int, n: int, t0_h: float) -> FloatArray:
        """(batch, n) noise of the readings at the ``n`` step boundaries from ``t0_h``."""
        return np.stack(
            [self.noise_std_c * _stream(self.seed, 2, t0_h, b).standard_normal(n)
             for b in range(batch)]
        )  # fmt: skip

    def read(self, t_c: FloatArray) -> FloatArray:
        """Rounded readings of (noisy) temperatures ``t_c``."""
        if self.resolution_c <= 0:
            return np.asarray(t_c, dtype=float)
        return np.round(np.asarray(t_c, dtype=float) / self.resolution_c) * self.resolution_c


@dataclass(frozen=True)
class LostSamples:
    """Telemetry rows lost on the way, each with probability ``fraction``, seeded."""

    fraction: float = 0.03
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 <= self.fraction < 1.0:
            raise ValueError("fraction must lie in [0, 1)")

    def received(self, batch: int, n: int, t0_h: float) -> BoolArray:
        """(batch, n) whether each row of the ``n`` steps from ``t0_h`` arrives."""
        return np.stack(
            [_stream(self.seed, 3, t0_h, b).random(n) >= self.fraction for b in range(batch)]
        )

    def keep(self, ts_h: float) -> bool:
        """Whether the one row of the step starting at clock time ``ts_h`` arrives (the
        gateway loop's per-row form; a draw keyed by the row's time)."""
        return bool(_stream(self.seed, 4, ts_h).random() >= self.fraction)


@dataclass(frozen=True)
class GatewayOutages:
    """``per_week`` outages of ``duration_h`` whole hours in each week of the clock."""

    per_week: int = 1
    duration_h: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        if self.per_week < 0 or not 1 <= self.duration_h <= 168:
            raise ValueError("per_week must be ≥ 0 and duration_h in [1, 168]")

    def starts_h(self, week: int) -> list[int]:
        """Clock hours at which the outages of week ``week`` (hours ``168 w …``) begin."""
        rng = _stream(self.seed, 5, float(week) * 168.0)
        offsets = rng.integers(0, 168 - self.duration_h + 1, size=self.per_week)
        return sorted(int(168 * week + o) for o in offsets)

    def active(self, t_h: float) -> bool:
        """Whether the gateway is cut off at clock time ``t_h`` (hours)."""
        week = math.floor(t_h / 168.0)
        for w in (week - 1, week):  # an outage near a week's end runs into the next
            for start in self.starts_h(w):
                if start <= t_h + 1e-9 < start + self.duration_h:
                    return True
        return False


@dataclass(frozen=True)
class FieldConditions:
    """The faults of a field run (each ``None`` when off) and the gateway mode."""

    forecast: ForecastErrors | None = None
    sensor: SensorFaults | None = None
    lost: LostSamples | None = None
    outages: GatewayOutages | None = None
    gateway: GatewayMode = "power"
    setpoint: SetpointConfig = field(default_factory=SetpointConfig)

    def __post_init__(self) -> None:
        if self.gateway not in GATEWAY_MODES:
            raise ValueError(f"gateway: expected one of {GATEWAY_MODES}, got {self.gateway!r}")

    @classmethod
    def on(cls, seed: int = 0, gateway: GatewayMode = "power") -> FieldConditions:
        """Every fault at the issue's magnitudes; fault ``i`` seeded with ``seed + i``."""
        return cls(
            ForecastErrors(seed=seed),
            SensorFaults(seed=seed + 1),
            LostSamples(seed=seed + 2),
            GatewayOutages(seed=seed + 3),
            gateway,
        )

    @property
    def active(self) -> bool:
        """Whether anything departs from a perfect run with powers applied."""
        faults = (self.forecast, self.sensor, self.lost, self.outages)
        return any(f is not None for f in faults) or self.gateway != "power"

    def describe(self) -> dict[str, Any]:
        """JSON-ready description (each fault's settings, or null when off)."""
        out: dict[str, Any] = {"gateway": self.gateway}
        for name in FAULTS:
            fault = getattr(self, name)
            out[name] = None if fault is None else dict(fault.__dict__)
        return out

    def prepare(self, sim: HouseSimulator) -> None:
        """Give a fresh simulator this run's sensor and lost-row faults."""
        self.prepare_sensor(sim)
        if self.lost is not None:
            sim.received = self.lost.received(sim.truth.batch_size, sim.n_steps, float(sim.t_h[0]))

    def prepare_sensor(self, sim: HouseSimulator) -> None:
        """Give a fresh simulator this run's sensor faults (noise and resolution)."""
        if self.sensor is not None:
            B, n = sim.truth.batch_size, sim.n_steps
            sim.noise_c = self.sensor.noise_c(B, n + 1, float(sim.t_h[0]))
            sim.sensor_resolution_c = self.sensor.resolution_c


@dataclass(frozen=True)
class FieldEnvironment(Environment):
    """An :class:`~controller.sim.closed_loop.Environment` whose forecasts carry the field's
    errors and whose closed-loop runs apply its faults."""

    field: FieldConditions = field(default_factory=FieldConditions)

    def hourly_forecast(self, t0_h: float, hours: int) -> HourlyForecast:
        """The forecast for ``hours`` hours from ``t0_h``, with the field's forecast errors
        (issued at ``t0_h``) where there are any."""
        perfect = super().hourly_forecast(t0_h, hours)
        errors = self.field.forecast
        return perfect if errors is None else errors.apply(t0_h, perfect)

    def perfect(self) -> Environment:
        """The same weather and schedule without any field condition (for the oracle)."""
        return Environment(self.weather, self.schedule, self.dt_h)


@dataclass(frozen=True)
class HourPlanTrace:
    """A planning controller's first hour: (B,) start and end temperatures, (B, 2) kW."""

    x0_c: FloatArray
    x1_c: FloatArray
    u_kw: FloatArray


def setpoints_for(
    trace: HourPlanTrace, u_max_kw: FloatArray, config: SetpointConfig
) -> list[HourSetpoint]:
    """:func:`controller.setpoint.hour_setpoint` for every house of ``trace``; limits (B, 2)."""
    return [
        hour_setpoint(float(trace.x0_c[b]), float(trace.x1_c[b]), float(trace.u_kw[b, 0]),
                      float(trace.u_kw[b, 1]), float(u_max_kw[b, 0]), float(u_max_kw[b, 1]),
                      config)
        for b in range(trace.x0_c.shape[0])
    ]  # fmt: skip


@dataclass
class FieldStats:
    """What a field run's gateway did, in 5-minute steps by mode."""

    steps: dict[str, int] = field(default_factory=dict)
    outage_hours_h: list[float] = field(default_factory=list)  # clock hours cut off
    setpoints: list[HourSetpoint] = field(default_factory=list)
    setpoint_hours_h: list[float] = field(default_factory=list)  # clock hour of each

    def setpoint_modes(self, since_h: float = -np.inf) -> dict[str, int]:
        """How many hours (and houses) got each setpoint mode from clock hour ``since_h``."""
        modes: dict[str, int] = {}
        for s, t in zip(self.setpoints, self.setpoint_hours_h, strict=True):
            if t >= since_h:
                modes[s.mode] = modes.get(s.mode, 0) + 1
        return modes

    def count(self, mode: str) -> None:
        """Count one more 5-minute step in ``mode`` (``"outage"``, ``"setpoint"``, ``"power"``)."""
        self.steps[mode] = self.steps.get(mode, 0) + 1


class FieldGateway:
    """The gateway of an in-process field run: outages, setpoint-only or power mode.

    ``powers(k, acting, observe)`` returns the powers for step ``k``; ``acting`` says
    whether the controller's period starts there, ``observe()`` builds the observation.
    """

    def __init__(
        self,
        conditions: FieldConditions,
        controller: Controller,
        u_max_kw: FloatArray,
        thermostat: ThermostatConfig | None = None,
    ) -> None:
        self.conditions, self.controller = conditions, controller
        self.u_max_kw = np.asarray(u_max_kw, dtype=float)
        self.local = isinstance(controller, ThermostatController)
        self.thermostat = ThermostatController(self.u_max_kw, thermostat)
        B = self.u_max_kw.shape[0]
        self.setpoint_c: FloatArray | None = None  # the setpoint the gateway follows
        self.backup_allowed = np.ones(B, dtype=bool)
        self.u_hold = (np.zeros(B), np.zeros(B))
        self.stats = FieldStats()
        self._missed = False  # an outage ate the controller's last period start

    def _follow(self, obs: Observation, setpoint_c: FloatArray, backup: BoolArray) -> Any:
        local = replace(obs, target_c=setpoint_c)  # type: ignore[arg-type]  # (B,) setpoints
        p_hp, p_bh = self.thermostat.act(local)
        return p_hp, np.where(backup, p_bh, 0.0)

    def powers(
        self, k: int, acting: bool, observe: Callable[[], Observation]
    ) -> tuple[FloatArray, FloatArray]:
        """Powers (kW), each (B,), for the step starting now (class docstring)."""
        outages = self.conditions.outages
        if self.local:
            if acting:
                self.u_hold = self.controller.act(observe())
            return self.u_hold
        obs = observe()
        if outages is not None and outages.active(obs.t_h):
            # The last fallback_schedule: the comfort schedule, backup allowed.
            if abs(obs.t_h - round(obs.t_h)) < 1e-9:
                self.stats.outage_hours_h.append(float(round(obs.t_h)))
            self._missed = self._missed or acting
            self.stats.count("outage")
            B = self.u_max_kw.shape[0]
            return self._follow(obs, np.full(B, obs.target_c), np.ones(B, dtype=bool))
        if acting or self._missed:
            self._missed = False
            self.u_hold = self.controller.act(obs)
            trace: HourPlanTrace | None = getattr(self.controller, "last_hour_plan", None)
            if self.conditions.gateway == "setpoint" and trace is not None:
                hours = setpoints_for(trace, self.u_max_kw, self.conditions.setpoint)
                self.stats.setpoints.extend(hours)
                self.stats.setpoint_hours_h.extend([obs.t_h] * len(hours))
                self.setpoint_c = np.array([h.setpoint_c for h in hours])
                self.backup_allowed = np.array([h.backup_allowed for h in hours])
            else:
                self.setpoint_c = None
        if self.setpoint_c is not None:
            self.stats.count("setpoint")
            return self._follow(obs, self.setpoint_c, self.backup_allowed)
        self.stats.count("power")
        return self.u_hold
