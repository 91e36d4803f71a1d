"""``bldgctl simulate``: run controllers in closed loop on a simulated house and score them.

The house is stepped every 5 minutes; the thermostat acts every 5 minutes, the oracle and
the MPC every hour. One run writes ``kpis.json``, ``timeseries.csv`` and PNG plots into
``--out``; ``--compare a,b,c`` runs several controllers on the same weather, prints one
table, writes it to ``comparison.json``, overlays them in the plots and keeps each run's
files in ``--out/<controller>/``.
"""

from __future__ import annotations

import importlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from service.cli.app import app

if TYPE_CHECKING:  # the heavy imports (torch, matplotlib, pvlib) wait for the command
    import pandas as pd
    from rich.table import Table

    from controller.kpis import CostWeights, Kpis
    from controller.sim.closed_loop import ClosedLoopResult, Controller, Environment
    from controller.sim.field import FieldConditions
    from controller.sim.house import House
    from controller.sim.learned import LearnedMpcController
    from controller.sim.overrides import Equipment, Override
    from controller.sim.weather import WeatherYear

_TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("cost_usd", "cost $", "{:.2f}"),
    ("energy_kwh", "energy kWh", "{:.1f}"),
    ("backup_kwh", "backup kWh", "{:.1f}"),
    ("discomfort_degch", "discomfort °C·h", "{:.1f}"),
    ("daily_peak_sum_kw", "Σ daily peaks kW", "{:.1f}"),
    ("peak_kw", "peak kW", "{:.2f}"),
    ("ppd_mean", "PPD mean %", "{:.1f}"),
    ("t_min_c", "T min °C", "{:.2f}"),
)


class _OptionError(Exception):
    """A bad command-line value; printed as one line naming the option."""

    def __init__(self, option: str, message: str) -> None:
        first_line = message.strip().splitlines()[0] if message.strip() else "invalid value"
        super().__init__(f"{option}: {first_line}")


def _parse_controllers(controller: str, compare: str | None) -> list[str]:
    from controller.sim.controllers import controller_names

    # Importing the module registers the learned controllers (imitation, mpc-*).
    importlib.import_module("controller.sim.learned")

    option = "--compare" if compare else "--controller"
    names = [n.strip() for n in (compare or controller).split(",") if n.strip()]
    known = controller_names()
    for name in names:
        if name not in known:
            raise _OptionError(option, f"unknown controller {name!r}; expected {', '.join(known)}")
    if not names or len(set(names)) != len(names):
        raise _OptionError(option, "give one or more distinct controller names")
    return names


def _parse_theta_cost(text: str | None) -> dict[str, float] | None:
    if text is None:
        return None
    parts = text.split(",")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) and v > 0 for v in values):
        raise _OptionError("--theta-cost", f"need three positive numbers O,R1,R2, got {text!r}")
    return dict(zip(("O", "R1", "R2"), values, strict=True))


def _load_inputs(
    weather: str, house_file: Path | None, theta_cost: str | None
) -> tuple[WeatherYear, House]:
    from controller.sim.house import House, HouseError, load_house
    from controller.sim.weather import WeatherError, load_weather

    try:
        year = load_weather(weather)
    except WeatherError as exc:
        raise _OptionError("--weather", str(exc)) from None
    try:
        house = load_house(house_file)
    except HouseError as exc:
        raise _OptionError("--house", str(exc)) from None
    cost = _parse_theta_cost(theta_cost)
    if cost is not None:
        house = House(**{**house.__dict__, "theta_cost": cost})
    return year, house


def _timeseries(result: ClosedLoopResult, weights: CostWeights) -> pd.DataFrame:
    import pandas as pd

    from controller.kpis import cumulative_cost

    return pd.DataFrame(
        {
            "ts": result.ts[:-1],
            "t_h": result.t_h[:-1],
            "t_in_c": result.t_in_c[0, :-1],
            "t_in_measured_c": result.telemetry.t_in_c[0],
            "target_c": result.target_c[:-1],
            "t_out_c": result.t_out_c,
            "q_sol_wm2": result.q_sol_wm2,
            "p_hp_kw": result.p_hp_kw[0],
            "p_bh_kw": result.p_bh_kw[0],
            "cost_cum_usd": cumulative_cost(result, weights)[1:],
        }
    )


def _write_run(
    out: Path, result: ClosedLoopResult, kpis: Kpis, weights: CostWeights, meta: dict[str, Any]
) -> None:
    from controller.kpis import COMFORT_ASSUMPTIONS

    out.mkdir(parents=True, exist_ok=True)
    document = {
        "controller": result.controller,
        **meta,
        "weights": weights.to_dict(),
        "comfort_assumptions": COMFORT_ASSUMPTIONS,
        "kpis": kpis.to_dict(),
        "wall_s": result.wall_s,
    }
    (out / "kpis.json").write_text(json.dumps(document, indent=2) + "\n", encoding="utf-8")
    _timeseries(result, weights).to_csv(out / "timeseries.csv", index=False, float_format="%.10g")


def _parse_field(
    on: bool,
    switches: dict[str, bool | None],
    seed_text: str,
    seeds: dict[str, str | None],
    gateway: str,
) -> FieldConditions:
    """The field conditions of the options: ``--field`` turns every fault on, each switch
    overrides it for its fault; fault i is seeded ``--field-seed`` + i unless its own seed
    is given."""
    from controller.sim.field import (
        FAULTS,
        GATEWAY_MODES,
        FieldConditions,
        ForecastErrors,
        GatewayOutages,
        LostSamples,
        SensorFaults,
    )

    if gateway not in GATEWAY_MODES:
        raise _OptionError("--gateway", f"expected power or setpoint, got {gateway!r}")
    base = int(_number("--field-seed", seed_text, 0, 2**31, steps_per_unit=1))
    kinds = {"forecast": ForecastErrors, "sensor": SensorFaults, "lost": LostSamples,
             "outages": GatewayOutages}  # fmt: skip
    options = {"forecast": "--forecast-seed", "sensor": "--sensor-seed",
               "lost": "--lost-seed", "outages": "--outage-seed"}  # fmt: skip
    faults: dict[str, Any] = {}
    for i, name in enumerate(FAULTS):
        wanted = on if switches[name] is None else bool(switches[name])
        text = seeds[name]
        seed = base + i if text is None else int(_number(options[name], text, 0, 2**31, 1))
        faults[name] = kinds[name](seed=seed) if wanted else None
    return FieldConditions(**faults, gateway=gateway)


def _field_line(conditions: FieldConditions) -> str:
    """One line naming the field conditions of a run."""
    from controller.sim.field import FAULTS

    parts = []
    for name in FAULTS:
        fault = getattr(conditions, name)
        parts.append(f"{name} off" if fault is None else f"{name} on (seed {fault.seed})")
    return f"field conditions: {', '.join(parts)}; gateway {conditions.gateway}"


def _field_stats(result: ClosedLoopResult) -> dict[str, Any]:
    """What a field run's gateway did, over the scored period (JSON-ready)."""
    stats = result.field_stats
    t0 = float(result.t_h[0])
    return {
        "steps": dict(stats.steps),
        "outage_hours": sum(1 for h in stats.outage_hours_h if h >= t0),
        "setpoint_modes": stats.setpoint_modes(t0),
    }


def _learned_meta(
    ctrl: LearnedMpcController, env: Environment, start_day: int, days: float
) -> dict[str, Any]:
    """What a learned run adds to kpis.json: its options, initial fit, final θ and, for a
    learned θ_state, its state losses on the week after the run under the thermostat."""
    import torch

    from controller.model.params import CostParams, ThermalParams
    from controller.sim.learned import heldout_losses

    frame = ctrl.trajectory()
    state = [n for n in ("C", "R_m", "R_out", "T_m", "eta", "alpha")]
    inside = all(
        bool(((frame[n] >= frame[f"{n}_low"]) & (frame[n] <= frame[f"{n}_high"])).all())
        for n in state
    )
    meta: dict[str, Any] = {
        "learned": {
            "calibration": ctrl.options.calibration,
            "cost_form": ctrl.options.cost_form,
            "perfect_model": ctrl.options.perfect_model,
            "explore_sigma_kw": ctrl.options.explore_sigma_kw,
            "history_days": ctrl.options.history_days,
            "initial_fit": ctrl.initial_fit_info(),
            "theta_state_final": {n: float(frame[n].iloc[-1]) for n in state},
            "theta_cost_final": {n: float(frame[n].iloc[-1]) for n in ("O", "R1", "R2")},
            "theta_state_inside_bounds_every_hour": inside,
            "updates_accepted": int(frame["accepted"].sum()) if "accepted" in frame else 0,
        }
    }
    if not ctrl.options.perfect_model:
        heldout_day = start_day + math.ceil(days)
        week: dict[str, Any] = {"start_day": heldout_day, "days": 7}
        for when, row in (("initial", frame.iloc[0]), ("final", frame.iloc[-1])):
            theta = torch.tensor([[float(row[n]) for n in state]], dtype=torch.float64)
            params = ThermalParams.from_tensor(theta)
            week[f"{when}_theta_state, thermostat"] = heldout_losses(
                params, ctrl.house, env, heldout_day
            )
        cost = CostParams.from_dicts([{n: float(frame[n].iloc[-1]) for n in ("O", "R1", "R2")}])
        week["final_theta_state, mpc with it (frozen)"] = heldout_losses(
            params, ctrl.house, env, heldout_day, cost=cost
        )
        meta["learned"]["heldout_week"] = week
    return meta


def _write_parameters(out: Path, ctrl: LearnedMpcController) -> None:
    from controller.experiments.params_plot import plot_parameters

    frame = ctrl.trajectory()
    frame.to_csv(out / "params.csv", index=False, float_format="%.10g")
    model = "true θ_state" if ctrl.options.perfect_model else "θ_state learned online"
    plot_parameters(frame, out / "params.png", f"{ctrl.name}: {model}, θ_cost per hour")


def _tariff_lines(
    results: dict[str, ClosedLoopResult], kpis: dict[str, Kpis], weights: CostWeights
) -> list[str]:
    """Under an hourly tariff: each controller's energy share in the cheap hours, and its
    cost gap to the oracle when the oracle ran."""
    import numpy as np

    from controller.sim.tariffs import cheap_hour_share

    if np.size(weights.w_e) < 2:
        return []
    lines = []
    oracle = kpis.get("oracle")
    for name, result in results.items():
        power = (result.p_hp_kw[0] + result.p_bh_kw[0]).astype(float)
        share = cheap_hour_share(np.asarray(result.t_h[:-1], dtype=float), power, weights.w_e)
        text = f"{name}: {100 * share:.1f} % of the energy in the cheap hours"
        if oracle is not None and name != "oracle":
            gap = kpis[name].cost_usd - oracle.cost_usd
            text += f"; cost gap to the oracle {gap:+.2f} $"
        lines.append(text)
    return lines


def _table(kpis: dict[str, Kpis], wall_s: dict[str, float]) -> Table:
    from rich.table import Table

    table = Table(title="Closed-loop KPIs (true indoor temperature, 5-minute resolution)")
    table.add_column("controller", style="bold")
    for _, header, _ in _TABLE_COLUMNS:
        table.add_column(header, justify="right")
    first = next(iter(kpis))
    compare = len(kpis) > 1
    if compare:
        table.add_column(f"cost vs {first}", justify="right")
    table.add_column("runtime s", justify="right")
    base = kpis[first].cost_usd
    for name, k in kpis.items():
        values = k.to_dict()
        change = [f"{100.0 * (k.cost_usd / base - 1.0):+.1f} %" if base else "n/a"]
        table.add_row(
            name,
            *(fmt.format(values[key]) for key, _, fmt in _TABLE_COLUMNS),
            *(change if compare else []),
            f"{wall_s[name]:.1f}",
        )
    return table


def _number(
    option: str,
    text: str,
    low: float,
    high: float,
    steps_per_unit: int = 0,
    *,
    open_low: bool = False,
) -> float:
    """``text`` as a finite number in [low, high] (or (low, high]), whole steps if asked."""
    try:
        value = float(text)
    except ValueError:
        raise _OptionError(option, f"must be a number, got {text!r}") from None
    if not (math.isfinite(value) and (low < value if open_low else low <= value) and value <= high):
        interval = f"{'(' if open_low else '['}{low:g}, {high:g}]"
        raise _OptionError(option, f"must lie in {interval}, got {text}")
    if steps_per_unit and abs(value * steps_per_unit - round(value * steps_per_unit)) > 1e-6:
        what = "an integer" if steps_per_unit == 1 else "a whole number of 5-minute steps"
        raise _OptionError(option, f"must be {what}, got {text}")
    return value


@dataclass(frozen=True)
class _Home:
    """The home features of a run: equipment limits and target overrides (clock hours)."""

    equipment: Equipment
    holds: list[Override]
    away: list[Override]


def _parse_span(
    option: str, text: str | None, unit_h: float, run_h: float, t0_h: float
) -> Override | None:
    """``START:END@TARGET_C`` in units of ``unit_h`` hours from the run start, as clock
    hours; within the run and a target in [5, 35] °C."""
    from controller.sim.overrides import Override

    if text is None:
        return None
    unit = "DAY" if unit_h == 24.0 else "H"
    form = f"expected START_{unit}:END_{unit}@TARGET_C, got {text!r}"
    span, at, target = text.partition("@")
    start, colon, end = span.partition(":")
    if not (at and colon):
        raise _OptionError(option, form)
    try:
        a, e, c = float(start), float(end), float(target)
    except ValueError:
        raise _OptionError(option, form) from None
    if not all(math.isfinite(v) for v in (a, e, c)):
        raise _OptionError(option, form)
    if not 0 <= a * unit_h < e * unit_h <= run_h + 1e-9:
        raise _OptionError(
            option, f"need 0 ≤ start < end ≤ the run's {run_h / unit_h:g}, got {text}"
        )
    if not 5.0 <= c <= 35.0:
        raise _OptionError(option, f"target must lie in [5, 35] °C, got {target}")
    return Override(t0_h + a * unit_h, t0_h + e * unit_h, c)


def _parse_equipment(
    house: House, cap: str | None, hp_below: str | None, bh_above: str | None, hp_min: str | None
) -> Equipment:
    from controller.sim.overrides import Equipment

    values: dict[str, float] = {}
    if cap is not None:
        values["power_cap_kw"] = _number("--power-cap-kw", cap, 0, 1e3, open_low=True)
    if hp_below is not None:
        values["hp_lockout_below_c"] = _number("--hp-lockout-below-c", hp_below, -60, 40)
    if bh_above is not None:
        values["bh_lockout_above_c"] = _number("--bh-lockout-above-c", bh_above, -60, 40)
    if hp_min is not None:
        values["hp_min_kw"] = _number("--hp-min-kw", hp_min, 0, house.p_hp_max_kw)
    if values.get("hp_lockout_below_c", -math.inf) > values.get("bh_lockout_above_c", math.inf):
        raise _OptionError(
            "--bh-lockout-above-c", "must be ≥ --hp-lockout-below-c (neither could heat between)"
        )
    return Equipment(**values)


def _feature_lines(
    results: dict[str, ClosedLoopResult],
    equipment: Equipment,
    house: House,
    holds: list[Override],
    away: list[Override],
) -> list[str]:
    """One line per active home feature and controller: what the feature did."""
    from controller.sim.overrides import home_feature_effects

    lines = []
    for name, result in results.items():
        fx = home_feature_effects(result, equipment, house.schedule, holds, away)
        if "max_power_kw" in fx:
            lines.append(
                f"{name}: power cap — max total power {fx['max_power_kw']:.2f} kW "
                f"(cap {fx['power_cap_kw']:.2f} kW)"
            )
        if "backup_kwh_in_lockout" in fx:
            lines.append(
                f"{name}: backup lockout above {equipment.bh_lockout_above_c:g} °C — "
                f"{fx['backup_kwh_in_lockout']:.2f} kWh backup in {fx['bh_lockout_hours']:.0f} "
                "locked-out hours"
            )
        if "hp_kwh_in_lockout" in fx:
            lines.append(
                f"{name}: heat-pump lockout below {equipment.hp_lockout_below_c:g} °C — "
                f"{fx['hp_kwh_in_lockout']:.2f} kWh heat pump in {fx['hp_lockout_hours']:.0f} "
                "locked-out hours"
            )
        if "hp_below_min_hours" in fx:
            lines.append(
                f"{name}: minimum modulation {equipment.hp_min_kw:g} kW — "
                f"{fx['hp_below_min_hours']:.0f} hours with a heat-pump power below it"
            )
        for i, period in enumerate(away):
            if f"away{i}_mean_c" in fx:
                text = (
                    f"{name}: away at {period.target_c:g} °C — mean {fx[f'away{i}_mean_c']:.2f} °C"
                )
                if f"away{i}_kwh" in fx:
                    text += f", {fx[f'away{i}_kwh']:.2f} kWh while away"
                if f"away{i}_return_c" in fx:
                    text += (
                        f"; at the return {fx[f'away{i}_return_c']:.2f} °C "
                        f"(comfort target {fx[f'away{i}_comfort_c']:.2f} °C)"
                    )
                lines.append(text)
        for i, hold in enumerate(holds):
            if f"hold{i}_mean_c" in fx:
                lines.append(
                    f"{name}: hold — mean {fx[f'hold{i}_mean_c']:.2f} °C "
                    f"(setpoint {hold.target_c:g} °C)"
                )
    return lines


@app.command("simulate")
def simulate(
    controller: str = typer.Option(
        "mpc",
        "--controller",
        help="Controller to run: thermostat, oracle, mpc, imitation, mpc-initial, mpc-online.",
    ),
    compare: str | None = typer.Option(
        None, "--compare", help="Comma-separated controllers to run on the same weather."
    ),
    weather: str = typer.Option(
        "greensboro", "--weather", help="Built-in weather name or a TMY3 / EPW file path."
    ),
    start_day: str = typer.Option("11", "--start-day", metavar="N", help="First day, 1–365."),
    days: str = typer.Option("14", "--days", metavar="N", help="Length of the run in days."),
    house_file: Path | None = typer.Option(
        None,
        "--house",
        help="House JSON file, or a shipped house: example (default), two-node, heavy-two-node.",
    ),
    w_c: str = typer.Option("0.2", "--w-c", metavar="X", help="Discomfort price, $/(°C·h)."),
    w_e: str = typer.Option("0.15", "--w-e", metavar="X", help="Energy price, $/kWh."),
    w_d: str = typer.Option("0.8", "--w-d", metavar="X", help="Daily peak-power price, $/kW."),
    tariff: str = typer.Option(
        "flat",
        "--tariff",
        help="Energy price over time: flat (--w-e), day-night (same mean: nights 23–07 h at "
        "half, days at 1.25×) or a file of 24/8760 hourly $/kWh.",
    ),
    theta_cost: str | None = typer.Option(
        None, "--theta-cost", help="MPC θ_cost as O,R1,R2 (default: the house file's, or derived)."
    ),
    warmup_hours: str = typer.Option(
        "24", "--warmup-hours", metavar="H", help="Whole hours run before the start, not scored."
    ),
    perfect_model: bool = typer.Option(
        False, "--perfect-model", help="Learned controllers plan with the true θ_state."
    ),
    explore: str = typer.Option(
        "0", "--explore", metavar="SIGMA_KW", help="Learned controllers: heat-pump noise σ, kW."
    ),
    history_days: str = typer.Option(
        "14", "--history-days", metavar="N", help="Learned: days of thermostat history."
    ),
    cost_form: str = typer.Option(
        "paper",
        "--cost-form",
        help="Learned mpc-*: paper (θ_cost = O, R1, R2) or shaped (hourly offsets + linear).",
    ),
    power_cap_kw: str | None = typer.Option(
        None, "--power-cap-kw", metavar="X", help="Household cap on heat pump + backup, kW."
    ),
    bh_lockout_above_c: str | None = typer.Option(
        None, "--bh-lockout-above-c", metavar="X", help="No backup heat above this outdoor °C."
    ),
    hp_lockout_below_c: str | None = typer.Option(
        None, "--hp-lockout-below-c", metavar="X", help="No heat pump below this outdoor °C."
    ),
    hp_min_kw: str | None = typer.Option(
        None, "--hp-min-kw", metavar="X", help="Minimum heat-pump modulation, kW (0 or ≥ X)."
    ),
    away: str | None = typer.Option(
        None,
        "--away",
        metavar="START_DAY:END_DAY@TARGET_C",
        help="Away period, days from the run start, at a lower target; comfort schedule after.",
    ),
    hold: str | None = typer.Option(
        None,
        "--hold",
        metavar="START_H:END_H@SETPOINT_C",
        help="Temporary hold, hours from the run start.",
    ),
    field: bool = typer.Option(
        False,
        "--field",
        help="Field conditions: forecast errors, sensor noise and rounding, lost samples and "
        "gateway outages (each also on or off by its own switch).",
    ),
    forecast_errors: bool | None = typer.Option(
        None,
        "--forecast-errors/--no-forecast-errors",
        help="Forecast errors growing with lead time (σ 0.6 °C at 1 h to 2.5 °C at 24 h; "
        "daily lognormal irradiance factor, σ 0.35).",
    ),
    sensor_faults: bool | None = typer.Option(
        None,
        "--sensor-faults/--no-sensor-faults",
        help="Indoor sensor noise σ 0.15 °C, readings rounded to 0.1 °C.",
    ),
    lost_samples: bool | None = typer.Option(
        None, "--lost-samples/--no-lost-samples", help="3 % of the 5-minute samples lost."
    ),
    outages: bool | None = typer.Option(
        None,
        "--outages/--no-outages",
        help="One 4-hour gateway outage a week: the gateway runs the fallback schedule.",
    ),
    field_seed: str = typer.Option(
        "0", "--field-seed", metavar="N", help="Seed of the field faults (fault i: N + i)."
    ),
    forecast_seed: str | None = typer.Option(None, "--forecast-seed", metavar="N"),
    sensor_seed: str | None = typer.Option(None, "--sensor-seed", metavar="N"),
    lost_seed: str | None = typer.Option(None, "--lost-seed", metavar="N"),
    outage_seed: str | None = typer.Option(None, "--outage-seed", metavar="N"),
    gateway: str = typer.Option(
        "power",
        "--gateway",
        help="power: the planned powers are applied; setpoint: the house's PI thermostat "
        "with staged backup follows the setpoint and backup_allowed derived from the plan.",
    ),
    out: Path = typer.Option(Path("simulation"), "--out", help="Output directory."),
) -> None:
    """Simulate controllers on a house and weather; write KPIs, time series and plots."""
    from controller.kpis import CostWeights

    try:
        names = _parse_controllers(controller, compare)
        conditions = _parse_field(
            field,
            {"forecast": forecast_errors, "sensor": sensor_faults, "lost": lost_samples,
             "outages": outages},
            field_seed,
            {"forecast": forecast_seed, "sensor": sensor_seed, "lost": lost_seed,
             "outages": outage_seed},
            gateway,
        )  # fmt: skip
        first_day = _number("--start-day", start_day, 1, 365, steps_per_unit=1)
        n_days = _number("--days", days, 0, 366, steps_per_unit=288, open_low=True)
        warmup_h = _number("--warmup-hours", warmup_hours, 0, 720, steps_per_unit=1)
        prices = {
            o: _number(o, t, 0, 1e6) for o, t in (("--w-c", w_c), ("--w-e", w_e), ("--w-d", w_d))
        }
        sigma_kw = _number("--explore", explore, 0, 100)
        n_history = _number("--history-days", history_days, 3, 365, steps_per_unit=1)
        if cost_form not in ("paper", "shaped"):
            raise _OptionError("--cost-form", f"expected paper or shaped, got {cost_form!r}")
        if cost_form == "shaped" and "imitation" in names:
            raise _OptionError("--cost-form", "imitation learns the paper's θ_cost only")
        year, house = _load_inputs(weather, house_file, theta_cost)
        equipment = _parse_equipment(
            house, power_cap_kw, hp_lockout_below_c, bh_lockout_above_c, hp_min_kw
        )
        t0_h, run_h = 24.0 * (first_day - 1), 24.0 * n_days
        away_period = _parse_span("--away", away, 24.0, run_h, t0_h)
        hold_period = _parse_span("--hold", hold, 1.0, run_h, t0_h)
        if away_period is not None:
            hours = [away_period.start_h + k for k in range(int(24 * n_days) + 1)]
            normal = house.schedule.at_hours([h for h in hours if h < away_period.end_h])
            if not away_period.target_c < float(normal.max()):
                raise _OptionError("--away", "target must be lower than the comfort schedule then")
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise _OptionError("--out", f"cannot create {str(out)!r} ({exc.strerror})") from None
    except _OptionError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None

    from controller.sim.tariffs import TariffError, load_tariff

    try:
        w_e_tariff = load_tariff(tariff, prices["--w-e"])
    except TariffError as exc:
        typer.echo(f"error: --tariff: {exc}", err=True)
        raise typer.Exit(2) from None
    weights = CostWeights(w_e=w_e_tariff, w_c=prices["--w-c"], w_d=prices["--w-d"])
    try:
        learned = {
            "perfect_model": perfect_model,
            "explore_sigma_kw": sigma_kw,
            "cost_form": cost_form,
            "history_days": n_history,
        }
        home = _Home(
            equipment,
            [] if hold_period is None else [hold_period],
            [] if away_period is None else [away_period],
        )
        _run(
            names, year, house, weights, int(first_day), n_days, warmup_h, out, learned, home,
            conditions,
        )  # fmt: skip
    except (RuntimeError, ValueError, OSError) as exc:
        # A solver that fails (OracleError, MpcConvergenceError) or an unwritable output.
        text = str(exc).strip()
        typer.echo(f"error: {text.splitlines()[0] if text else type(exc).__name__}", err=True)
        raise typer.Exit(1) from None


def _savings_estimates(
    results: dict[str, ClosedLoopResult], weights: CostWeights, house: House
) -> dict[str, dict[str, Any]]:
    """Per controller other than the thermostat (when the thermostat ran too): the bill
    saving the savings report would estimate from its telemetry (controller.savings, the
    house's θ_state as the model) next to the true one, the thermostat run's bill."""
    if "thermostat" not in results or any(r.t_h.shape[0] % 12 != 1 for r in results.values()):
        return {}
    import numpy as np

    from controller.savings import figures
    from controller.sim.savings import estimate_run, steps_of_run

    steps = steps_of_run(results["thermostat"], weights)
    every = np.ones(steps.n_steps, dtype=bool)
    true_b = float(
        figures(steps, steps.p_hp_kw, steps.p_bh_kw, steps.t_in_c, every, weights.w_d).bill_usd[0]
    )
    out: dict[str, dict[str, Any]] = {}
    for name, result in results.items():
        if name == "thermostat" or true_b <= 0:
            continue
        est = estimate_run(
            result, weights, house.theta_state, (house.p_hp_max_kw, house.p_bh_max_kw)
        )
        actual = float(est.actual.bill_usd[0])
        out[name] = {
            "bill_usd": actual,
            "true_baseline_bill_usd": true_b,
            "estimated_baseline_bill_usd": float(est.baseline.bill_usd[0]),
            "true_pct": 100.0 * (true_b - actual) / true_b,
            "estimated_pct": est.savings_pct,
            "estimated_pct_band": est.savings_pct_band,
        }
    return out


def _run(
    names: list[str],
    year: WeatherYear,
    house: House,
    weights: CostWeights,
    start_day: int,
    days: float,
    warmup_h: float,
    out: Path,
    learned: dict[str, Any] | None = None,
    home: _Home | None = None,
    conditions: FieldConditions | None = None,
) -> None:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from controller.kpis import COMFORT_ASSUMPTIONS, compute_kpis
    from controller.sim.closed_loop import Environment, run_closed_loop
    from controller.sim.controllers import MpcController, build_controller
    from controller.sim.learned import (
        LEARNED,
        LearnedMpcController,
        LearnedOptions,
        build_learned_controller,
    )
    from controller.sim.overrides import Equipment, OverrideSchedule, home_feature_effects
    from controller.sim.plots import write_plots
    from controller.sim.simulator import TrueHouse

    # A pipe or a file gets a wide table rather than rich's 80-column default.
    console = Console() if sys.stdout.isatty() else Console(width=160)
    status = Console(stderr=True)
    home = home or _Home(Equipment(), [], [])
    schedule = house.schedule
    if home.holds or home.away:  # every controller and the KPIs see the effective target
        schedule = OverrideSchedule.wrap(house.schedule, home.holds, home.away)
    env = Environment(year, schedule)
    if conditions is not None and conditions.active:
        from controller.sim.field import FieldEnvironment

        env = FieldEnvironment(year, schedule, field=conditions)
    perfect_env = Environment(year, schedule)  # the oracle knows the true weather
    truth = TrueHouse.from_houses([house])
    meta = {
        "house": house.name,
        "weather": year.name,
        "start_day": start_day,
        "days": days,
        "warmup_hours": warmup_h,
        "step_minutes": 5,
    }
    if conditions is not None and conditions.active:
        meta["field"] = conditions.describe()
    results: dict[str, ClosedLoopResult] = {}
    kpis: dict[str, Kpis] = {}
    wall: dict[str, float] = {}
    for name in names:
        started = time.perf_counter()
        ctrl: Controller
        if name in LEARNED:
            options = LearnedOptions(**(learned or {}))
            ctrl = build_learned_controller(
                name, [house], truth, env, weights, options, equipment=home.equipment
            )
        else:
            run_env = perfect_env if name == "oracle" else env
            ctrl = build_controller(name, [house], truth, run_env, weights, home.equipment)
        with Progress(
            TextColumn(f"[bold]{name:>10}"),
            BarColumn(),
            TextColumn("{task.percentage:>5.1f} %"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=status,
            transient=False,
        ) as bar:
            task = bar.add_task(name, total=1.0)

            def advance(done: int, total: int, bar: Progress = bar, task: Any = task) -> None:
                if done % 12 == 0 or done == total:
                    bar.update(task, completed=done / total)

            result = run_closed_loop(
                truth, perfect_env if name == "oracle" else env, ctrl, start_day, days,
                progress=advance, warmup_h=warmup_h,
            )  # fmt: skip
        results[name], kpis[name] = result, compute_kpis(result, weights)
        wall[name] = time.perf_counter() - started
        run_meta = dict(meta)
        if home.equipment.active or home.holds or home.away:
            run_meta["home_features"] = home_feature_effects(
                result, home.equipment, house.schedule, home.holds, home.away
            )
        if isinstance(ctrl, MpcController):
            run_meta["theta_cost"] = ctrl.cost.to_dicts()[0]
        if result.field_stats is not None:
            run_meta["field_stats"] = _field_stats(result)
        run_dir = out / name if len(names) > 1 else out
        if isinstance(ctrl, LearnedMpcController):
            run_meta.update(_learned_meta(ctrl, env, start_day, days))
        _write_run(run_dir, result, kpis[name], weights, run_meta)
        if isinstance(ctrl, LearnedMpcController):
            _write_parameters(run_dir, ctrl)

    write_plots(list(results.values()), weights, out)
    if len(names) > 1:
        for name, result in results.items():
            write_plots([result], weights, out / name)
        comparison = {
            **meta,
            "weights": weights.to_dict(),
            "comfort_assumptions": COMFORT_ASSUMPTIONS,
            "controllers": {n: {**k.to_dict(), "wall_s": wall[n]} for n, k in kpis.items()},
        }
        savings = _savings_estimates(results, weights, house)
        if savings:
            comparison["savings_estimate"] = savings
        (out / "comparison.json").write_text(json.dumps(comparison, indent=2) + "\n", "utf-8")
        for name, item in savings.items():
            band = item["estimated_pct_band"]
            shown = "" if band is None else f" [{band[0]:.1f}, {band[1]:.1f}]"
            status.print(
                f"savings of {name}'s bill: estimated {item['estimated_pct']:.1f} %{shown} "
                f"(controller.savings, from θ_state and {name}'s telemetry), true "
                f"{item['true_pct']:.1f} % (the thermostat on the same weather)",
                markup=False,
            )
    console.print(_table(kpis, wall))
    for line in _tariff_lines(results, kpis, weights):
        console.print(line)
    for line in _feature_lines(results, home.equipment, house, home.holds, home.away):
        console.print(line, markup=False)
    if conditions is not None and conditions.active:
        console.print(_field_line(conditions), markup=False)
        for name, result in results.items():
            if result.field_stats is not None:
                stats = _field_stats(result)
                console.print(
                    f"{name}: gateway steps {stats['steps']}, outage hours "
                    f"{stats['outage_hours']}, setpoint modes {stats['setpoint_modes']}",
                    markup=False,
                )
    console.print(f"wrote {out}/")
