r"""Learned controllers in the simulator: the service's hourly agent in closed loop.

Three controllers are registered with :func:`controller.sim.controllers.register_controller`
(importing this module registers them):

* ``imitation`` — imitation learning (Eq. 6) on the thermostat history, then θ_state
  online; θ_cost stays the imitation's;
* ``mpc-initial`` — the same, with θ_cost from initial calibration (Eq. 7) before the run,
  then fixed;
* ``mpc-online`` — starts from the imitation θ_cost and takes one Eq. 7 gradient step on
  each hour's plan (online calibration).

Derivations and details: docs/simulation.md, "Learned controllers in the simulator".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import pandas as pd
import torch
from numpy.typing import NDArray

from controller.agent import hourly as agent
from controller.kpis import CostWeights
from controller.learning import (
    Exploration,
    HourlyData,
    LearningError,
    RewardWeights,
    cut_windows,
    state_loss,
)
from controller.learning.problems import PlanningProblems
from controller.learning.shaping import (
    ShapedCalibrationConfig,
    ShapedCalibrationState,
    ShapedCost,
    hours_of_steps,
    plan_shaped,
    shaped_initial_calibration,
    shaped_online_step,
)
from controller.model.params import COST_NAMES, STATE_NAMES, CostParams, ThermalParams
from controller.resample import CHANNELS, HourlySeries, resample_hourly
from controller.sim.closed_loop import Controller, Environment, Observation, run_closed_loop
from controller.sim.controllers import MpcController, register_controller
from controller.sim.house import House
from controller.sim.overrides import Equipment, away_steps
from controller.sim.simulator import SIM_DT_H, Telemetry, TrueHouse
from controller.sim.thermostat import thermostat_history

FloatArray = NDArray[np.float64]
Calibration = Literal["imitation", "initial", "online"]
CostForm = Literal["paper", "shaped"]
LEARNED: dict[str, Calibration] = {
    "imitation": "imitation",
    "mpc-initial": "initial",
    "mpc-online": "online",
}
# Resampling needs positive epoch seconds; the simulation clock may be negative (history
# before 1 January wraps the weather). A whole number of days keeps the hour of day.
_CLOCK_OFFSET_H = 24.0 * 400_000


@dataclass(frozen=True)
class LearnedOptions:
    """How a learned controller is set up.

    Attributes
    ----------
    calibration:
        Where θ_cost comes from: ``imitation``, ``initial`` or ``online`` (docs/simulation.md).
    perfect_model:
        Plan with the true θ_state and never update it.
    explore_sigma_kw:
        Initial standard deviation of the heat-pump exploration noise, kW (0: none).
    explore_half_life_h:
        Hours after which that standard deviation has halved.
    history_days:
        Days of thermostat history for the initial fit.
    window_h:
        Hours of recent data each online θ_state update sees (its last
        ``agent.online.holdout_h`` are the guard's held-out part).
    seed:
        Seed of the exploration noise.
    cost_form:
        ``paper``: θ_cost = (O, R1, R2), the service's agent throughout. ``shaped``: the
        hourly-shaped cost of :mod:`controller.learning.shaping` (tracking-target offsets
        per hour of day and linear control weights), calibrated against Eq. 7 in place of
        the paper's θ_cost; θ_state is learned by the agent all the same.
    agent, shaping:
        The agent's options (the service's defaults unless changed) and the shaped
        calibration's.
    """

    calibration: Calibration = "initial"
    perfect_model: bool = False
    explore_sigma_kw: float = 0.0
    explore_half_life_h: float = 168.0
    history_days: float = 14.0
    window_h: int = 168
    seed: int = 0
    cost_form: CostForm = "paper"
    agent: agent.AgentConfig = field(default_factory=agent.AgentConfig)
    shaping: ShapedCalibrationConfig = field(default_factory=ShapedCalibrationConfig)

    def __post_init__(self) -> None:
        if self.calibration not in ("imitation", "initial", "online"):
            raise ValueError(f"calibration: unknown mode {self.calibration!r}")
        if self.cost_form not in ("paper", "shaped"):
            raise ValueError(f"cost_form: unknown form {self.cost_form!r}")
        if self.cost_form == "shaped" and self.calibration == "imitation":
            raise ValueError("cost_form: imitation learns the paper's θ_cost only, not a shape")
        if self.explore_sigma_kw < 0 or self.history_days < 2:
            raise ValueError("explore_sigma_kw ≥ 0 and history_days ≥ 2 are required")
        if self.window_h < self.agent.online.holdout_h + self.agent.online.min_train_transitions:
            raise ValueError("window_h: too short for the guard's held-out part and training")


def reward_weights(weights: CostWeights) -> RewardWeights:
    """Eq. 7 prices of the agent; an hourly tariff enters at its mean price."""
    w_e = float(np.mean(np.atleast_1d(np.asarray(weights.w_e, dtype=float))))
    return RewardWeights(w_c=weights.w_c, w_e=w_e, w_d=weights.w_d)


def tariff_options(weights: CostWeights, t_h: float, horizon_h: int) -> dict[str, torch.Tensor]:
    """Hourly prices and Eq. 7 prices of the plan (:func:`controller.agent.hourly.hour_problem`)
    for ``horizon_h`` hours from clock time ``t_h``."""
    price = weights.energy_price(t_h + np.arange(horizon_h, dtype=float))
    return {
        "price_usd_per_kwh": torch.as_tensor(price, dtype=torch.float64)[None],
        "w_c": torch.tensor([weights.w_c], dtype=torch.float64),
        "w_d": torch.tensor([weights.w_d], dtype=torch.float64),
    }


def hourly_series(
    t_h: NDArray[np.floating[Any]], telemetry: Telemetry, t0_h: float, t1_h: float
) -> HourlySeries:
    """Hourly means of one house's telemetry on the simulation clock, hours [t0_h, t1_h).

    Parameters
    ----------
    t_h:
        (N,) clock time of each telemetry row, hours.
    telemetry:
        The run's telemetry.
    t0_h, t1_h:
        Whole hours that bound the series.
    """
    keep = telemetry.kept(0)  # lost rows (controller.sim.field) never reach the agent
    values = np.stack([getattr(telemetry, name)[0] for name in CHANNELS], axis=1)[keep]
    ts_s = np.round((np.asarray(t_h)[keep] + _CLOCK_OFFSET_H) * 3600.0).astype(np.int64)
    return resample_hourly(
        ts_s,
        values,
        start_hour_s=round((t0_h + _CLOCK_OFFSET_H) * 3600),
        end_hour_s=round((t1_h + _CLOCK_OFFSET_H) * 3600),
    )


def _join(history: HourlySeries, run: HourlySeries) -> HourlySeries:
    """The two series end to end, the history's last hour marked missing (see module)."""
    missing = history.missing.copy()
    missing[-1] = True
    return HourlySeries(
        hour_ts=np.concatenate([history.hour_ts, run.hour_ts]),
        values=np.concatenate([history.values, run.values]),
        coverage=np.concatenate([history.coverage, run.coverage]),
        n_samples=np.concatenate([history.n_samples, run.n_samples]),
        missing=np.concatenate([missing, run.missing]),
        defrost=np.concatenate([history.defrost, run.defrost]),
    )


class LearnedMpcController:
    """The agent of :mod:`controller.agent.hourly` acting hourly on one simulated house."""

    period_h = 1.0

    def __init__(
        self,
        name: str,
        house: House,
        truth: TrueHouse,
        env: Environment,
        weights: CostWeights,
        options: LearnedOptions | None = None,
        equipment: Equipment | None = None,
    ) -> None:
        if truth.batch_size != 1:
            raise ValueError(f"{name}: learned controllers run one house at a time")
        self.name, self.house, self.truth, self.env = name, house, truth, env
        self.options = options or LearnedOptions(calibration=LEARNED.get(name, "initial"))
        self.weights = reward_weights(weights)
        self.cost_weights = weights  # the hourly tariff, for the plan's price term
        self.equipment = equipment or Equipment()  # cap, lockouts, minimum modulation
        cfg = self.options.agent
        if self.options.perfect_model:
            # Imitation must not move the true θ_state; it still learns θ_cost.
            cfg = replace(cfg, imitation=replace(cfg.imitation, fit_state=False))
        self.config = cfg
        self.cop = house.cop()
        self.u_max = torch.as_tensor(truth.u_max_kw, dtype=torch.float64)
        self.explore = (
            Exploration((self.options.explore_sigma_kw, 0.0), self.options.explore_half_life_h)
            if self.options.explore_sigma_kw > 0
            else None
        )
        self.model: agent.AgentModel | None = None
        self.fit: agent.InitialFit | None = None
        self.imitation_cost: CostParams | None = None
        self._t0_h = 0.0
        self._history: HourlySeries | None = None
        self._hour = 0
        self._rejections = torch.zeros(1, dtype=torch.int64)
        self._u_prev: torch.Tensor | None = None
        self._rows: list[dict[str, Any]] = []
        self.shaped: ShapedCalibrationState | None = None
        self.shaped_info: dict[str, float] = {}
        self.last_hour_plan: Any = None  # controller.sim.field.HourPlanTrace of the last plan

    # -- the first call: history and initial fit --------------------------------------

    def _targets(self, hour_starts_h: FloatArray) -> torch.Tensor:
        return torch.as_tensor(self.env.schedule.at_hours(hour_starts_h), dtype=torch.float64)[None]

    def _start(self, t0_h: float) -> None:
        self._t0_h = t0_h
        hours = round(24.0 * self.options.history_days)
        first_h = t0_h - hours
        day = int(np.floor(first_h / 24.0))
        lead_h = first_h - 24.0 * day  # hours from that day's 00:00 to the history start
        year_h = float(self.env.weather.hours)
        start_day = int(day % round(year_h / 24.0)) + 1
        days = (hours + lead_h) / 24.0
        telemetry = thermostat_history(self.truth, self.env, start_day, days, warmup_h=24.0)
        # Back onto a continuous clock that ends where the run starts.
        t_h = t0_h - hours - lead_h + SIM_DT_H * np.arange(telemetry.t_in_c.shape[1])
        self._history = hourly_series(t_h, telemetry, first_h, t0_h)
        data = agent.data_from_series(self._history)
        target = self._targets(first_h + np.arange(hours, dtype=np.float64))
        init = self.truth.params if self.options.perfect_model else None
        self.fit = agent.initial_fit(
            data, target, self.u_max, self.weights, self.config, init=init, cop=self.cop
        )
        assert self.fit.imitation_cost is not None  # initial_fit always sets it
        self.imitation_cost = self.fit.imitation_cost
        model = self.fit.model
        if self.options.calibration != "initial":
            start = agent.CalibrationState.start(self.imitation_cost)
            model = agent.AgentModel(model.params, start)
        self.model = model
        if self.options.cost_form == "shaped":
            self.shaped = self._shaped_start(data, target, first_h)

    def _shaped_start(
        self, data: HourlyData, target: torch.Tensor, first_h: float
    ) -> ShapedCalibrationState:
        """The shaped cost's start: calibrated on the agent's problems (``initial``), or
        the imitation θ_cost with zero offsets (``online``)."""
        assert self.model is not None
        cfg = self.config
        if self.options.calibration == "online":
            linear = 0.1 * self.model.cost.stack()[:, 1:] * self.u_max
            return ShapedCalibrationState.start(ShapedCost.start(self.model.cost, linear))
        # The agent's calibration problems (its most recent windows), with their hours.
        win = cut_windows(data, target, cfg.horizon_h, cfg.calibration_stride_h)
        keep = torch.arange(win.count)[-cfg.calibration_windows :]
        problems = PlanningProblems.from_windows(win, self.u_max)
        problems = problems.select(keep)
        start_hour = torch.as_tensor(np.round(first_h + win.start[keep].numpy()) % 24)
        result = shaped_initial_calibration(
            self.model.params,
            problems,
            hours_of_steps(start_hour, cfg.horizon_h),
            self.weights,
            self.model.cost,
            self.options.shaping,
            dt_h=cfg.dt_h,
            cop=self.cop,
        )
        self.shaped_info = {
            "reward_start_usd": float(result.reward_initial[0]),
            "reward_best_usd": float(result.reward_best[0]),
        }
        return ShapedCalibrationState.start(result.shaped)

    # -- every hour ---------------------------------------------------------------------

    def _window(self, now_h: float, telemetry: Telemetry) -> HourlyData | None:
        assert self._history is not None
        n = telemetry.t_in_c.shape[1]
        t_h = self._t0_h + SIM_DT_H * np.arange(n)
        run = hourly_series(t_h, telemetry, self._t0_h, now_h)
        series = _join(self._history, run) if len(run) else self._history
        keep = self.options.window_h
        if len(series) < keep:
            return None
        tail = HourlySeries(
            *(getattr(series, f)[-keep:] for f in HourlySeries.__dataclass_fields__)
        )
        return agent.data_from_series(tail)

    def act(self, obs: Observation) -> tuple[FloatArray, FloatArray]:
        """Update θ_state and θ_cost as the agent does, plan, apply the first hour."""
        if self.model is None:
            self._start(obs.t_h)
        assert self.model is not None
        cfg, row = self.config, {"t_h": obs.t_h, "ts": obs.ts}
        if not self.options.perfect_model and self._hour > 0:
            window = self._window(obs.t_h, obs.history())
            if window is not None:
                update = agent.update_state(
                    self.model.params, window, self._rejections, cfg, cop=self.cop
                )
                self._rejections = update.rejections
                self.model = agent.AgentModel(update.params, self.model.calibration)
                row.update(
                    accepted=bool(update.result.accepted[0]),
                    reason=update.result.reasons[0],
                    heldout_before_c2=float(update.result.loss_before[0]),
                    heldout_after_c2=float(update.result.loss_after[0]),
                    fallback=bool(update.fallback[0]),
                    anomalous_hours=(
                        0 if update.anomalous_hours is None else int(update.anomalous_hours[0])
                    ),
                )
        forecast = obs.env.hourly_forecast(obs.t_h, cfg.horizon_h)

        def rows(values: FloatArray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(values, dtype=float)[None], dtype=torch.float64)

        problem = agent.hour_problem(
            torch.as_tensor(np.asarray(obs.t_in_c, dtype=float)),
            rows(forecast.t_out_c),
            rows(forecast.q_sol_wm2),
            rows(forecast.x_target_c),
            self.u_max,
            **tariff_options(self.cost_weights, obs.t_h, cfg.horizon_h),
            **self.equipment.hour_problem_options(1),
            away_steps=torch.as_tensor(away_steps(obs.env.schedule, obs.t_h, cfg.horizon_h))[None],
            min_indoor_c=torch.tensor([self.house.min_indoor_c], dtype=torch.float64),
        )
        u_init = None
        if self._u_prev is not None:  # warm start: the last plan shifted by one hour
            u_init = torch.cat([self._u_prev[:, 1:], self._u_prev[:, -1:]], dim=1)
        if self.shaped is None:
            if self.options.calibration == "online":
                self.model, reward = agent.calibrate_online(
                    self.model, problem, self.weights, cfg, cop=self.cop
                )
                row["reward_before_usd"] = float(reward[0])
            u_plan = agent.plan(self.model, problem, cfg, u_init=u_init, cop=self.cop).u_kw
        else:
            u_plan = self._plan_shaped(obs.t_h, problem, u_init, row)
        self._u_prev = u_plan
        self._trace_plan(obs, u_plan, forecast)
        u0 = u_plan[:, 0]
        if self.explore is not None:
            u0 = self.explore.perturb(u0, torch.zeros_like(self.u_max), self.u_max, self._hour)
        self._record(row, u0)
        self._hour += 1
        u = u0.numpy()
        return u[:, 0].copy(), u[:, 1].copy()

    def _trace_plan(self, obs: Observation, u_plan: torch.Tensor, forecast: Any) -> None:
        """Keep the first planned hour for a setpoint-only gateway (controller.sim.field): the
        model's end-of-hour temperature under the planned powers and the forecast."""
        from controller.model.thermal import simulate_hours
        from controller.sim.field import HourPlanTrace

        assert self.model is not None
        x0 = np.asarray(obs.t_in_c, dtype=float)

        def first(values: FloatArray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(values, dtype=float)[None, :1])

        with torch.no_grad():
            x1 = simulate_hours(
                self.model.params, torch.as_tensor(x0), u_plan[:, :1],
                first(forecast.t_out_c), first(forecast.q_sol_wm2), cop=self.cop,
            )  # fmt: skip
        u0 = u_plan[:, 0].numpy().copy()
        self.last_hour_plan = HourPlanTrace(x0, x1[:, 0].numpy().copy(), u0)

    def _plan_shaped(
        self,
        t_h: float,
        problem: PlanningProblems,
        u_init: torch.Tensor | None,
        row: dict[str, Any],
    ) -> torch.Tensor:
        """Online step (``online`` mode) and plan with the shaped cost."""
        assert self.model is not None and self.shaped is not None
        cfg = self.config
        hours = hours_of_steps(torch.tensor([round(t_h) % 24]), cfg.horizon_h)
        if self.options.calibration == "online":
            self.shaped, reward = shaped_online_step(
                self.shaped,
                self.model.params,
                problem,
                hours,
                self.weights,
                settings=cfg.calibration_adam,
                offset_limit_c=self.options.shaping.offset_limit_c,
                dt_h=cfg.dt_h,
                cop=self.cop,
            )
            row["reward_before_usd"] = float(reward[0])
        try:
            with torch.no_grad():
                sol = plan_shaped(
                    self.model.params,
                    self.shaped.shaped.raw,
                    problem,
                    hours,
                    dt_h=cfg.dt_h,
                    cop=self.cop,
                    u_init=u_init,
                )
        except LearningError as exc:
            raise agent.AgentError(f"the MPC failed: {exc}") from exc
        return sol.u

    def _record(self, row: dict[str, Any], u0: torch.Tensor) -> None:
        assert self.model is not None
        row.update(self.model.params.to_dicts()[0])
        if self.shaped is None:
            row.update(self.model.cost.to_dicts()[0])
        else:
            shape = self.shaped.shaped.to_json()[0]
            offsets = shape.pop("offsets_c")
            assert isinstance(offsets, list)
            row.update(shape)
            row.update({f"offset_h{h:02d}_c": v for h, v in enumerate(offsets)})
        row.update(p_hp_kw=float(u0[0, 0]), p_bh_kw=float(u0[0, 1]))
        self._rows.append(row)

    def trajectory(self) -> pd.DataFrame:
        """One row per hour: θ_state and θ_cost in use, the guard's outcome, the action,
        and the physical bounds (``<name>_low``, ``<name>_high``) and true values
        (``<name>_true``) of θ_state."""
        frame = pd.DataFrame(self._rows)
        bounds = self.config.bounds.ranges
        true = self.truth.params.to_dicts()[0]
        for n in STATE_NAMES:
            frame[f"{n}_low"], frame[f"{n}_high"] = bounds[n]
            frame[f"{n}_true"] = true[n]
        leading = ["ts", "t_h", *STATE_NAMES, *COST_NAMES]
        return frame[leading + [c for c in frame.columns if c not in leading]]

    def initial_fit_info(self) -> dict[str, Any]:
        """The initial fit's losses, identifiability summary and both θ_cost (JSON-ready)."""
        if self.fit is None or self.imitation_cost is None:
            return {}
        info: dict[str, Any] = {
            "losses": self.fit.losses[0],
            "identifiability_summary": self.fit.summaries[0],
            "imitation_theta_cost": self.imitation_cost.to_dicts()[0],
            "calibrated_theta_cost": self.fit.model.cost.to_dicts()[0],
        }
        if self.shaped is not None:
            info["shaped_calibration"] = self.shaped_info
        return info


def heldout_losses(
    params: ThermalParams,
    house: House,
    env: Environment,
    start_day: int,
    days: float = 7.0,
    cost: CostParams | None = None,
) -> dict[str, float]:
    """State losses of θ_state on telemetry that no learned controller trained on.

    The house is run by the thermostat, or, given ``cost``, by the MPC with ``params`` and
    ``cost`` held fixed (the learned controller's own regime, learning frozen). The
    telemetry goes through the service's path (resampling, boundary estimate).

    Parameters
    ----------
    params:
        θ_state of the house (B = 1).
    house:
        The house.
    env:
        Weather and comfort schedule.
    start_day, days:
        First day (from 00:00, wrapping over the year end) and length, days.
    cost:
        Optional θ_cost: run the MPC instead of the thermostat.

    Returns
    -------
    dict
        ``one_step_mse_c2`` and ``multi_step_24h_mse_c2``, °C².
    """
    truth = TrueHouse.from_houses([house])
    year_days = round(env.weather.hours / 24)
    day = (start_day - 1) % year_days + 1
    if cost is None:
        telemetry = thermostat_history(truth, env, day, days, warmup_h=24.0)
    else:
        mpc = MpcController(params, cost, truth.u_max_kw, house.cop())
        telemetry = run_closed_loop(truth, env, mpc, day, days, warmup_h=24.0).telemetry
    t0_h = 24.0 * (day - 1)
    t_h = t0_h + SIM_DT_H * np.arange(telemetry.t_in_c.shape[1])
    data = agent.data_from_series(hourly_series(t_h, telemetry, t0_h, t0_h + 24.0 * days))
    cop = house.cop()
    with torch.no_grad():
        one = state_loss(params, data, 1, cop=cop)
        multi = state_loss(params, data, 24, cop=cop)
    return {"one_step_mse_c2": float(one[0]), "multi_step_24h_mse_c2": float(multi[0])}


def build_learned_controller(
    name: str,
    houses: Sequence[House],
    truth: TrueHouse,
    env: Environment,
    weights: CostWeights,
    options: LearnedOptions | None = None,
    equipment: Equipment | None = None,
) -> LearnedMpcController:
    """A learned controller by ``name`` (one of :data:`LEARNED`).

    Parameters
    ----------
    name:
        One of :data:`LEARNED`.
    houses:
        The B houses.
    truth:
        Their simulated physics.
    env:
        Weather and comfort schedule.
    weights:
        The Eq. 7 prices.
    options:
        Learning options (default :class:`LearnedOptions`).
    equipment:
        Limits within which it plans.

    Returns
    -------
    LearnedMpcController
        The controller.
    """
    if name not in LEARNED:
        raise KeyError(f"unknown learned controller {name!r}; expected one of {list(LEARNED)}")
    if len(houses) != 1:
        raise ValueError(f"{name}: learned controllers run one house at a time")
    options = replace(options or LearnedOptions(), calibration=LEARNED[name])
    return LearnedMpcController(name, houses[0], truth, env, weights, options, equipment)


def _factory(name: str) -> Any:
    def make(
        houses: Sequence[House],
        truth: TrueHouse,
        env: Environment,
        weights: CostWeights,
        equipment: Equipment | None = None,
    ) -> Controller:
        return build_learned_controller(name, houses, truth, env, weights, equipment=equipment)

    return make


_HELP = {
    "imitation": "imitation-learned MPC (Eq. 6) on 14 days of thermostat history; θ_state online",
    "mpc-initial": "imitation, then initial calibration of θ_cost (Eq. 7); θ_state online",
    "mpc-online": "imitation θ_cost, one Eq. 7 gradient step every hour; θ_state online",
}
for _name in LEARNED:
    register_controller(_name, _factory(_name), _HELP[_name])

__all__ = [
    "LEARNED",
    "LearnedMpcController",
    "LearnedOptions",
    "build_learned_controller",
    "heldout_losses",
    "hourly_series",
    "reward_weights",
]
