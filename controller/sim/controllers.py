"""Controllers for simulation by name: thermostat, oracle and the MPC, plus a registry.

``build_controller(name, ...)`` makes any registered controller for a batch of houses; a
learned controller (imitation, mpc-initial, mpc-online) registers a factory with
:func:`register_controller` and is then available to ``bldgctl simulate`` by name.

Derivations and details: docs/simulation.md, "Simulated controllers".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from numpy.typing import NDArray

from controller.agent.comfort_floor import enforce_floor
from controller.kpis import CostWeights
from controller.model.params import CostParams, ThermalParams
from controller.model.thermal import CopModel
from controller.mpc import mpc_plan
from controller.sim.closed_loop import (
    ClosedLoopResult,
    Controller,
    Environment,
    HourlyForecast,
    Observation,
    run_closed_loop,
)
from controller.sim.house import House
from controller.sim.oracle import OracleController
from controller.sim.overrides import Equipment, away_steps
from controller.sim.simulator import TrueHouse
from controller.sim.thermostat import ThermostatController
from controller.sim.weather import WeatherYear

FloatArray = NDArray[np.float64]


def default_cost_params(house: House, weights: CostWeights) -> CostParams:
    r"""A plausible, uncalibrated θ_cost from the prices and the equipment limits.

    Each quadratic weight is set so that its marginal cost equals the linear price of
    Eq. 7 at a reference point: :math:`O\,\delta = w_c` at a deviation δ = 0.5 °C,
    :math:`R_1 u = \bar w_e` at half the heat-pump limit, and
    :math:`R_2 u = \bar w_e + w_d` at half the backup limit (the backup heater is what
    sets the daily peak). :math:`\bar w_e` is the mean energy price. A later calibration
    (initial or online, Appendix B.2) replaces this.
    """
    w_e = float(np.mean(np.atleast_1d(np.asarray(weights.w_e, dtype=float))))
    w_c = max(weights.w_c, 1e-6)
    half_bh = 0.5 * max(house.p_bh_max_kw, 1e-3)
    return CostParams.create(
        O=w_c / 0.5,
        R1=max(w_e, 1e-6) / (0.5 * house.p_hp_max_kw),
        R2=(max(w_e, 1e-6) + weights.w_d) / half_bh,
    )


class MpcController:
    """Hourly 24-hour MPC on the 2R1C model (see docs/simulation.md)."""

    name = "mpc"
    period_h = 1.0

    def __init__(
        self,
        params: ThermalParams,
        cost: CostParams,
        u_max_kw: FloatArray,
        cop: CopModel,
        horizon_h: int = 24,
        weights: CostWeights | None = None,
        equipment: Equipment | None = None,
        min_indoor_c: FloatArray | None = None,
        calibrate: NDArray[np.bool_] | None = None,
    ) -> None:
        if params.batch_size != cost.batch_size or params.batch_size != len(u_max_kw):
            raise ValueError("mpc: θ_state, θ_cost and limits need one row per house")
        self.params, self.cost, self.cop, self.horizon_h = params, cost, cop, horizon_h
        self.weights = weights
        self.equipment = equipment or Equipment()
        self.u_max = torch.as_tensor(np.asarray(u_max_kw, dtype=float))
        # Comfort floor per house, °C (controller.agent.comfort_floor); None: none.
        self.min_indoor_c = (
            None
            if min_indoor_c is None
            else torch.as_tensor(np.asarray(min_indoor_c, dtype=float)).reshape(-1)
        )
        # Houses whose θ_cost is calibrated to ``weights`` at the first hour
        # (controller.sim.calibration); the others keep ``cost``.
        self.calibrate = None if calibrate is None or not np.any(calibrate) else calibrate
        self._u_prev: torch.Tensor | None = None
        self.last_hour_plan: Any = None  # controller.sim.field.HourPlanTrace of the last plan

    def act(self, obs: Observation) -> tuple[FloatArray, FloatArray]:
        """Plan from the measured temperature; apply the first hour's powers."""
        B, H = self.params.batch_size, self.horizon_h
        if self.calibrate is not None:
            self._calibrate(obs.t_h, obs.env)
        forecast = obs.env.hourly_forecast(obs.t_h, H)

        def rows(values: FloatArray) -> torch.Tensor:
            return torch.as_tensor(np.tile(values, (B, 1)), dtype=torch.float64)

        u_init = None
        if self._u_prev is not None:  # warm start: last plan shifted by one hour
            u_init = torch.cat([self._u_prev[:, 1:], self._u_prev[:, -1:]], dim=1)
        hourly = self.weights is not None and np.size(self.weights.w_e) > 1
        away = away_steps(obs.env.schedule, obs.t_h, H)
        if hourly or self.equipment.active or bool(away.any()):
            return self._act_with_tariff(
                obs, forecast, rows, u_init, self.weights or CostWeights(), away
            )
        with torch.no_grad():
            solution = mpc_plan(
                self.params,
                self.cost,
                torch.as_tensor(np.asarray(obs.t_in_c, dtype=float)),
                rows(forecast.t_out_c),
                rows(forecast.q_sol_wm2),
                rows(forecast.x_target_c),
                torch.zeros_like(self.u_max),
                self.u_max,
                1.0,
                cop=self.cop,
                u_init=u_init,
            )
            x_plan, u_plan = solution.x, solution.u
            if self.min_indoor_c is not None:
                x_plan, u_plan = enforce_floor(
                    self.params, torch.as_tensor(np.asarray(obs.t_in_c, dtype=float)),
                    rows(forecast.t_out_c), rows(forecast.q_sol_wm2), solution.x, solution.u,
                    self.min_indoor_c, self.u_max[:, None, :].expand(B, H, 2), cop=self.cop,
                )  # fmt: skip
        self._u_prev = u_plan
        self._trace(obs, x_plan, u_plan)
        u0 = u_plan[:, 0].numpy()
        return u0[:, 0].copy(), u0[:, 1].copy()

    def _calibrate(self, t_h: float, env: Environment) -> None:
        """θ_cost of the houses in ``self.calibrate``, calibrated to the run's prices."""
        from controller.sim.calibration import calibrate_sim_cost

        assert self.calibrate is not None
        weights = self.weights or CostWeights()
        with torch.enable_grad():
            cost = calibrate_sim_cost(
                self.params, env, weights, self.u_max, t_h, self.cop, [self.cost]
            )
        mask = torch.as_tensor(np.asarray(self.calibrate, dtype=bool))
        self.cost = CostParams(
            *(torch.where(mask, getattr(cost, n), getattr(self.cost, n)) for n in ("O", "R1", "R2"))
        )
        self.calibrate = None

    def _trace(self, obs: Observation, x: torch.Tensor, u: torch.Tensor) -> None:
        """Keep the first planned hour for a setpoint-only gateway (controller.sim.field)."""
        from controller.sim.field import HourPlanTrace

        x0 = np.asarray(obs.t_in_c, dtype=float)
        self.last_hour_plan = HourPlanTrace(x0, x[:, 0].numpy().copy(), u[:, 0].numpy().copy())

    def _act_with_tariff(
        self,
        obs: Observation,
        forecast: HourlyForecast,
        rows: Callable[[FloatArray], torch.Tensor],
        u_init: torch.Tensor | None,
        weights: CostWeights,
        away: NDArray[np.bool_],
    ) -> tuple[FloatArray, FloatArray]:
        """The agent's plan with the hourly price term (κ calibrated against Eq. 7), the
        equipment limits and one-sided discomfort on the ``away`` steps (H,)."""
        from controller.agent import hourly as agent
        from controller.learning import CalibrationState

        B, H = self.params.batch_size, self.horizon_h
        price = weights.energy_price(obs.t_h + np.arange(H, dtype=float))
        problem = agent.hour_problem(
            torch.as_tensor(np.asarray(obs.t_in_c, dtype=float)), rows(forecast.t_out_c),
            rows(forecast.q_sol_wm2), rows(forecast.x_target_c), self.u_max,
            price_usd_per_kwh=rows(price), w_c=torch.full((B,), weights.w_c, dtype=torch.float64),
            w_d=torch.full((B,), weights.w_d, dtype=torch.float64),
            away_steps=torch.as_tensor(np.tile(away, (B, 1))), min_indoor_c=self.min_indoor_c,
            **self.equipment.hour_problem_options(B),
        )  # fmt: skip
        model = agent.AgentModel(self.params, CalibrationState.start(self.cost))
        plan = agent.plan(model, problem, u_init=u_init, cop=self.cop)
        self._u_prev = plan.u_kw
        self._trace(obs, plan.x_c, plan.u_kw)
        u0 = plan.u_kw[:, 0].numpy()
        return u0[:, 0].copy(), u0[:, 1].copy()


class ControllerFactory(Protocol):
    """Makes a controller for houses, their truth, the environment, prices and limits."""

    def __call__(
        self,
        houses: Sequence[House],
        truth: TrueHouse,
        env: Environment,
        weights: CostWeights,
        equipment: Equipment | None = None,
    ) -> Controller: ...


@dataclass(frozen=True)
class _Entry:
    factory: ControllerFactory
    help: str


def _thermostat(
    houses: Sequence[House],
    truth: TrueHouse,
    env: Environment,
    weights: CostWeights,
    equipment: Equipment | None = None,
) -> Controller:
    # The baseline's own staging knows nothing of the limits; it sees the effective target.
    return ThermostatController(truth.u_max_kw)


def _oracle(
    houses: Sequence[House],
    truth: TrueHouse,
    env: Environment,
    weights: CostWeights,
    equipment: Equipment | None = None,
) -> Controller:
    return OracleController(truth, env, weights, equipment=equipment)


def _mpc(
    houses: Sequence[House],
    truth: TrueHouse,
    env: Environment,
    weights: CostWeights,
    equipment: Equipment | None = None,
) -> Controller:
    costs = [h.cost_params() or default_cost_params(h, weights) for h in houses]
    cost = CostParams(*(torch.cat([getattr(c, n) for c in costs]) for n in ("O", "R1", "R2")))
    params = ThermalParams.from_dicts([h.theta_state for h in houses])
    return MpcController(
        params, cost, truth.u_max_kw, houses[0].cop(), weights=weights, equipment=equipment,
        min_indoor_c=np.array([h.min_indoor_c for h in houses]),
        calibrate=np.array([h.theta_cost is None for h in houses]),
    )  # fmt: skip


_REGISTRY: dict[str, _Entry] = {
    "thermostat": _Entry(_thermostat, "reactive PI thermostat with staged backup, every 5 min"),
    "oracle": _Entry(_oracle, "hourly LP with the true house and a perfect forecast"),
    "mpc": _Entry(_mpc, "hourly 24 h MPC on the house's θ_state and θ_cost"),
}


def register_controller(name: str, factory: ControllerFactory, help: str = "") -> None:
    """Make a controller available by ``name`` (replacing any of the same name)."""
    _REGISTRY[name] = _Entry(factory, help)


def controller_names() -> list[str]:
    """Registered controller names, in registration order."""
    return list(_REGISTRY)


def controller_help(name: str) -> str:
    """One line on the registered controller ``name``."""
    return _REGISTRY[name].help


def build_controller(
    name: str,
    houses: Sequence[House],
    truth: TrueHouse,
    env: Environment,
    weights: CostWeights,
    equipment: Equipment | None = None,
) -> Controller:
    """The controller registered as ``name`` for the houses.

    Parameters
    ----------
    name:
        A registered controller's name (``KeyError`` if unknown).
    houses:
        The B houses.
    truth:
        Their simulated physics.
    env:
        Weather and comfort schedule.
    weights:
        The Eq. 7 prices.
    equipment:
        Limits within which the controllers that plan (mpc, oracle, learned) plan.

    Returns
    -------
    Controller
        The controller.
    """
    if name not in _REGISTRY:
        raise KeyError(f"unknown controller {name!r}; expected one of {controller_names()}")
    return _REGISTRY[name].factory(houses, truth, env, weights, equipment)


def simulate_controller(
    name: str,
    house: House,
    weather: WeatherYear,
    start_day: int,
    days: float,
    weights: CostWeights | None = None,
    warmup_h: float = 0.0,
) -> ClosedLoopResult:
    """One house, one named controller, in closed loop: the short way to run a simulation.

    Score it with :func:`controller.kpis.compute_kpis`; ``.telemetry`` is what the gateway
    would have posted (e.g. the thermostat's history for imitation learning).

    Parameters
    ----------
    name:
        A registered controller's name.
    house:
        The house.
    weather:
        The weather year.
    start_day, days:
        First day of the year (0-based) and length of the run, days.
    weights:
        The Eq. 7 prices (default :class:`~controller.kpis.CostWeights`).
    warmup_h:
        Warm-up hours before ``start_day`` (see :func:`run_closed_loop`).

    Returns
    -------
    ClosedLoopResult
        The run.
    """
    weights = weights or CostWeights()
    truth = TrueHouse.from_houses([house])
    env = Environment(weather, house.schedule)
    controller = build_controller(name, [house], truth, env, weights)
    return run_closed_loop(truth, env, controller, start_day, days, warmup_h=warmup_h)
