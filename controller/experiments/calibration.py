r"""Fig. 2 of the paper: imitation against initial and online calibration of θ_cost under a
perfect model, and the response to the discomfort price.

Every run is a closed loop of :func:`controller.sim.closed_loop.run_closed_loop` on the house
simulator with 24 hours of warm-up, scored by :func:`controller.kpis.compute_kpis`:

* the references ``thermostat`` (the existing controller) and ``oracle`` (the LP with the
  true house and a perfect forecast);
* the learned controllers of :mod:`controller.sim.learned` with
  ``perfect_model=True``: ``imitation`` (the imitation θ_cost), ``mpc-initial`` (initial
  calibration) and ``mpc-online`` (one Eq. 7 step per hour from the imitation θ_cost),
  each optionally also with the hourly-shaped cost (:mod:`controller.learning.shaping`);
* the sweep: ``mpc-initial`` at each discomfort price w_c of ``w_c_sweep``.

Derivations and details: docs/simulation.md, "Experiment: calibration of θ_cost (Fig. 2)".
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.kpis import CostWeights, Kpis, compute_kpis, cumulative_cost
from controller.sim.closed_loop import ClosedLoopResult, Environment, run_closed_loop
from controller.sim.controllers import build_controller
from controller.sim.house import House, SimulatorOptions
from controller.sim.learned import LearnedOptions, build_learned_controller
from controller.sim.simulator import TrueHouse
from controller.sim.weather import WeatherYear

FloatArray = NDArray[np.float64]
ProgressCallback = Callable[[str], None]


@dataclass(frozen=True)
class CalibrationExperimentConfig:
    """Options of :func:`run_calibration_experiment`.

    Attributes
    ----------
    start_day, days, warmup_h:
        The scored period (from 00:00 of ``start_day``) and the unscored warm-up before it.
    weights:
        Eq. 7 prices of the main comparison (w_c = 0.2 $/°C·h in the paper).
    w_c_sweep:
        Discomfort prices for the ``mpc-initial`` sweep (empty: no sweep).
    cost_forms:
        ``paper`` and/or ``shaped``: the θ_cost forms to run ``mpc-initial`` and
        ``mpc-online`` with.
    references:
        Also run the thermostat and the oracle.
    ideal_house:
        Remove the simulator's departures from the 2R1C model (see docs/simulation.md).
    history_days:
        Days of thermostat history for the learned controllers' imitation.
    learned:
        Template of the learned controllers' options (agent and calibration settings);
        ``perfect_model``, ``cost_form`` and ``history_days`` are set per run.
    """

    start_day: int = 11
    days: float = 14.0
    warmup_h: float = 24.0
    weights: CostWeights = field(default_factory=CostWeights)
    w_c_sweep: tuple[float, ...] = (0.02, 0.2, 2.0)
    cost_forms: tuple[str, ...] = ("paper", "shaped")
    references: bool = True
    ideal_house: bool = False
    history_days: float = 14.0
    learned: LearnedOptions = field(default_factory=LearnedOptions)

    def __post_init__(self) -> None:
        if not self.days > 0 or self.warmup_h < 0 or self.history_days < 2:
            raise ValueError("days > 0, warmup_h ≥ 0 and history_days ≥ 2 are required")
        if not set(self.cost_forms) <= {"paper", "shaped"} or not self.cost_forms:
            raise ValueError(f"cost_forms: expected paper and/or shaped, got {self.cost_forms}")
        if any(not w >= 0 for w in self.w_c_sweep):
            raise ValueError("w_c_sweep: prices must be ≥ 0")


@dataclass(frozen=True)
class Run:
    """One closed-loop run: its result, KPIs, daily costs and (learned) parameter rows."""

    label: str
    controller: str
    weights: CostWeights
    result: ClosedLoopResult
    kpis: Kpis
    daily_cost_usd: FloatArray
    parameters: list[dict[str, Any]] | None = None
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class CalibrationExperiment:
    """The runs of the comparison (by label) and of the sweep (by cost form, then w_c)."""

    config: CalibrationExperimentConfig
    house: str
    runs: dict[str, Run]
    sweep: dict[str, dict[float, Run]]

    def summary(self) -> dict[str, Any]:
        """JSON-ready KPIs, daily costs and the findings the docs report."""
        runs = {
            label: {
                "controller": run.controller,
                "kpis": run.kpis.to_dict(),
                "daily_cost_usd": run.daily_cost_usd.tolist(),
                **({"learned": run.info} if run.info else {}),
            }
            for label, run in self.runs.items()
        }
        sweep = {
            form: {
                f"{w_c:g}": {
                    "discomfort_degch": run.kpis.discomfort_degch,
                    "energy_kwh": run.kpis.energy_kwh,
                    "backup_kwh": run.kpis.backup_kwh,
                    "cost_usd": run.kpis.cost_usd,
                }
                for w_c, run in sorted(by_price.items())
            }
            for form, by_price in self.sweep.items()
        }
        return {
            "house": self.house,
            "start_day": self.config.start_day,
            "days": self.config.days,
            "ideal_house": self.config.ideal_house,
            "weights": self.config.weights.to_dict(),
            "runs": runs,
            "w_c_sweep": sweep,
            "findings": findings(self),
        }


def findings(experiment: CalibrationExperiment) -> dict[str, Any]:
    """The measured checks: cost against the thermostat and the oracle, the w_c ordering
    and the day from which online calibration's daily cost is within 10 % of initial's."""
    out: dict[str, Any] = {}
    runs = experiment.runs
    base = runs.get("thermostat")
    oracle = runs.get("oracle")
    for label, run in runs.items():
        entry: dict[str, float] = {}
        if base is not None and base.kpis.cost_usd > 0:
            entry["vs_thermostat_pct"] = 100.0 * (run.kpis.cost_usd / base.kpis.cost_usd - 1)
        if oracle is not None and oracle.kpis.cost_usd > 0:
            entry["vs_oracle_pct"] = 100.0 * (run.kpis.cost_usd / oracle.kpis.cost_usd - 1)
        if entry:
            out[f"cost {label}"] = entry
    for form, by_price in experiment.sweep.items():
        if len(by_price) < 2:
            continue
        ordered = [by_price[w] for w in sorted(by_price)]
        discomfort = [r.kpis.discomfort_degch for r in ordered]
        energy = [r.kpis.energy_kwh for r in ordered]
        out[f"w_c sweep ({form})"] = {
            "w_c": sorted(by_price),
            "discomfort_strictly_decreases": bool(np.all(np.diff(discomfort) < 0)),
            "energy_increases": bool(np.all(np.diff(energy) > 0)),
        }
    for form in ("paper", "shaped"):
        initial, online = runs.get(f"mpc-initial ({form})"), runs.get(f"mpc-online ({form})")
        if initial is None or online is None:
            continue
        ratio = online.daily_cost_usd / np.maximum(initial.daily_cost_usd, 1e-9)
        within = np.abs(ratio - 1.0) <= 0.10
        # The first day from which every later day is within 10 % (1-based; None: never).
        day = next((d + 1 for d in range(len(within)) if within[d:].all()), None)
        out[f"online vs initial ({form})"] = {
            "daily_ratio": ratio.tolist(),
            "within_10pct_from_day": day,
            "within_10pct_by_day_7": bool(len(within) >= 7 and within[6]),
        }
    return out


def daily_costs(result: ClosedLoopResult, weights: CostWeights) -> FloatArray:
    """Cost ($) of each whole day of the run, from the running cost at day boundaries."""
    cumulative = cumulative_cost(result, weights)
    per_day = round(24.0 / result.dt_h)
    boundaries = cumulative[::per_day]
    return np.diff(boundaries)


def ideal(house: House) -> House:
    """The house without the simulator's departures from the 2R1C model."""
    return replace(house, simulator=SimulatorOptions(seed=house.simulator.seed))


def run_calibration_experiment(
    house: House,
    weather: WeatherYear,
    config: CalibrationExperimentConfig | None = None,
    *,
    progress: ProgressCallback | None = None,
) -> CalibrationExperiment:
    """Run the comparison and the sweep (see docs/simulation.md).

    Parameters
    ----------
    house:
        The simulated house.
    weather:
        The weather year.
    config:
        The experiment's options (default :class:`CalibrationExperimentConfig`).
    progress:
        Called as the runs advance.
    """
    cfg = config or CalibrationExperimentConfig()
    house = ideal(house) if cfg.ideal_house else house
    truth = TrueHouse.from_houses([house])
    env = Environment(weather, house.schedule)

    def closed_loop(label: str, name: str, weights: CostWeights, form: str | None) -> Run:
        if progress is not None:
            progress(label)
        if form is None:
            ctrl = build_controller(name, [house], truth, env, weights)
        else:
            options = replace(
                cfg.learned,
                perfect_model=True,
                cost_form="shaped" if form == "shaped" else "paper",
                history_days=cfg.history_days,
            )
            ctrl = build_learned_controller(name, [house], truth, env, weights, options)
        result = run_closed_loop(truth, env, ctrl, cfg.start_day, cfg.days, warmup_h=cfg.warmup_h)
        parameters = info = None
        trajectory = getattr(ctrl, "trajectory", None)
        if trajectory is not None:
            parameters = trajectory().to_dict(orient="records")
            info = ctrl.initial_fit_info()  # type: ignore[attr-defined]
        return Run(
            label,
            name,
            weights,
            result,
            compute_kpis(result, weights),
            daily_costs(result, weights),
            parameters,
            info or {},
        )

    runs: dict[str, Run] = {}
    if cfg.references:
        for name in ("thermostat", "oracle"):
            runs[name] = closed_loop(name, name, cfg.weights, None)
    runs["imitation"] = closed_loop("imitation", "imitation", cfg.weights, "paper")
    for form in cfg.cost_forms:
        for name in ("mpc-initial", "mpc-online"):
            label = f"{name} ({form})"
            runs[label] = closed_loop(label, name, cfg.weights, form)
    sweep: dict[str, dict[float, Run]] = {}
    for form in cfg.cost_forms if cfg.w_c_sweep else ():
        sweep[form] = {}
        for w_c in cfg.w_c_sweep:
            weights = replace(cfg.weights, w_c=float(w_c))
            same = f"mpc-initial ({form})"
            if w_c == cfg.weights.w_c and same in runs:
                sweep[form][float(w_c)] = runs[same]
            else:
                label = f"mpc-initial ({form}), w_c = {w_c:g}"
                sweep[form][float(w_c)] = closed_loop(label, "mpc-initial", weights, form)
    return CalibrationExperiment(cfg, house.name, runs, sweep)
