"""``bldgctl experiment``: the paper's experiments as commands.

* ``experiment sysid`` — Fig. 1: online system identification in a simulated 2R1C house
  with known parameters; plots and ``summary.json``;
* ``experiment calibration`` — Fig. 2: imitation against initial and online calibration
  under a perfect model, the discomfort-price sweep and the KPI table.

Both take ``--days`` and ``--seeds`` (or sweep) options so a test can run them tiny.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from service.cli.app import app

if TYPE_CHECKING:
    from controller.sim.house import House
    from controller.sim.weather import WeatherYear

experiment_app = typer.Typer(
    help="Run the paper's experiments (Fig. 1 system identification, Fig. 2 calibration).",
    no_args_is_help=True,
)
app.add_typer(experiment_app, name="experiment")


class _OptionError(Exception):
    """A bad command-line value, printed as one line that starts with the option."""


def _int(option: str, text: str, low: int, high: int) -> int:
    try:
        value = float(text)
    except ValueError:
        raise _OptionError(f"{option}: must be an integer, got {text!r}") from None
    if not (math.isfinite(value) and value == int(value) and low <= value <= high):
        raise _OptionError(f"{option}: must be an integer in [{low}, {high}], got {text}")
    return int(value)


def _float(option: str, text: str, low: float, high: float) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _OptionError(f"{option}: must be a number, got {text!r}") from None
    if not (math.isfinite(value) and low <= value <= high):
        raise _OptionError(f"{option}: must lie in [{low:g}, {high:g}], got {text}")
    return value


def _inputs(weather: str, house_file: Path | None) -> tuple[WeatherYear, House]:
    from controller.sim.house import HouseError, load_house
    from controller.sim.weather import WeatherError, load_weather

    try:
        year = load_weather(weather)
    except WeatherError as exc:
        raise _OptionError(f"--weather: {exc}") from None
    try:
        house = load_house(house_file)
    except HouseError as exc:
        raise _OptionError(f"--house: {exc}") from None
    return year, house


def _out_dir(out: Path) -> Path:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _OptionError(f"--out: cannot create {str(out)!r} ({exc.strerror})") from None
    return out


def _write_json(path: Path, document: dict[str, Any]) -> None:
    path.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n", encoding="utf-8")


def _fail(exc: Exception, code: int) -> typer.Exit:
    text = str(exc).strip()
    typer.echo(f"error: {text.splitlines()[0] if text else type(exc).__name__}", err=True)
    return typer.Exit(code)


@experiment_app.command("sysid")
def sysid(
    out: Path = typer.Option(Path("experiment-sysid"), "--out", help="Output directory."),
    days: str = typer.Option("14", "--days", metavar="N", help="Days of online learning."),
    history_days: str = typer.Option(
        "14", "--history-days", metavar="N", help="Days of thermostat history for imitation."
    ),
    seeds: str = typer.Option("5", "--seeds", metavar="K", help="Randomly initialised runs."),
    seed: str = typer.Option("0", "--seed", metavar="S", help="Random seed."),
    start_day: str = typer.Option("11", "--start-day", metavar="N", help="First online day."),
    weather: str = typer.Option("greensboro", "--weather", help="Weather name or TMY3/EPW path."),
    house_file: Path | None = typer.Option(
        None,
        "--house",
        help="House whose θ_state, limits and COP are the truth (default: example).",
    ),
    explore_kw: str = typer.Option(
        "1.0", "--explore", metavar="SIGMA_KW", help="Initial exploration noise σ, kW."
    ),
    noise_c: str = typer.Option("0", "--noise-c", metavar="C", help="Sensor noise σ, °C."),
    imitation_epochs: str = typer.Option("30", "--imitation-epochs", metavar="N"),
) -> None:
    """Fig. 1: online system identification of a simulated 2R1C with known parameters."""
    from controller.experiments.sysid import SysIdExperimentConfig

    try:
        sigma = _float("--explore", explore_kw, 0.0, 100.0)
        cfg = SysIdExperimentConfig(
            start_day=_int("--start-day", start_day, 1, 365),
            history_days=_int("--history-days", history_days, 2, 365),
            online_days=_int("--days", days, 1, 365),
            seeds=_int("--seeds", seeds, 0, 100),
            seed=_int("--seed", seed, 0, 2**31 - 1),
            explore_sigma_kw=(sigma, sigma),
            noise_c=_float("--noise-c", noise_c, 0.0, 5.0),
            imitation_epochs=_int("--imitation-epochs", imitation_epochs, 0, 10_000),
        )
        year, house = _inputs(weather, house_file)
        out = _out_dir(out)
    except _OptionError as exc:
        raise _fail(exc, 2) from None
    try:
        _run_sysid(cfg, year, house, out)
    except (RuntimeError, ValueError, OSError) as exc:
        raise _fail(exc, 1) from None


def _run_sysid(cfg: Any, year: WeatherYear, house: House, out: Path) -> None:
    import torch
    from rich.console import Console
    from rich.table import Table

    from controller.experiments.sysid import run_sysid_experiment
    from controller.experiments.sysid_plots import write_sysid_plots

    torch.set_num_threads(1)  # tiny batched problems: threads only add overhead
    status = Console(stderr=True)
    with status.status("system identification experiment…") as spinner:

        def progress(kind: str, done: int, total: int) -> None:
            if done % 24 == 0 or done == total:
                spinner.update(f"{kind}: online hour {done}/{total}")

        result = run_sysid_experiment(
            house.thermal_params(),
            (house.p_hp_max_kw, house.p_bh_max_kw),
            year,
            house.schedule,
            cfg,
            cop=house.cop(),
            progress=progress,
        )
    summary = {
        "experiment": "sysid (paper Fig. 1)",
        "house": house.name,
        "weather": year.name,
        "config": {
            "start_day": cfg.start_day,
            "history_days": cfg.history_days,
            "online_days": cfg.online_days,
            "seeds": cfg.seeds,
            "seed": cfg.seed,
            "window_h": cfg.window_h,
            "steps_per_hour": cfg.steps_per_hour,
            "lr": cfg.lr,
            "explore_sigma_kw": list(cfg.explore_sigma_kw),
            "noise_c": cfg.noise_c,
        },
        **result.summary(),
    }
    _write_json(out / "summary.json", summary)
    write_sysid_plots(result, out)
    table = Table(title="Online system identification: final parameters")
    for column in ("parameterisation", "condition", "L_SysID start→end", "left bounds", "final"):
        table.add_column(column)
    for kind, run in summary["runs"].items():
        for name, c in run["conditions"].items():
            start, end = c["l_sysid_initial"], c["l_sysid_final"]
            values = ", ".join(
                f"{k}={v:.3g}" if v is not None else f"{k}=nan"
                for k, v in c["final_theta_state"].items()
            )
            table.add_row(
                kind,
                name,
                f"{start:.3g} → {end:.3g}" if start is not None and end is not None else "n/a",
                "yes" if c["ever_left_bounds"] else "no",
                values,
            )
    Console(width=160).print(table)
    typer.echo(f"wrote {out}/")


@experiment_app.command("calibration")
def calibration(
    out: Path = typer.Option(Path("experiment-calibration"), "--out", help="Output directory."),
    days: str = typer.Option("14", "--days", metavar="N", help="Days of the scored run."),
    start_day: str = typer.Option("11", "--start-day", metavar="N", help="First day, 1–365."),
    history_days: str = typer.Option(
        "14", "--history-days", metavar="N", help="Days of thermostat history for imitation."
    ),
    weather: str = typer.Option("greensboro", "--weather", help="Weather name or TMY3/EPW path."),
    house_file: Path | None = typer.Option(None, "--house", help="House JSON (default: example)."),
    w_c: str = typer.Option("0.2", "--w-c", metavar="X", help="Discomfort price, $/(°C·h)."),
    w_e: str = typer.Option("0.15", "--w-e", metavar="X", help="Energy price, $/kWh."),
    w_d: str = typer.Option("0.8", "--w-d", metavar="X", help="Daily peak-power price, $/kW."),
    sweep: str = typer.Option(
        "0.02,0.2,2", "--sweep", metavar="LIST", help="w_c values for the sweep ('' for none)."
    ),
    cost_forms: str = typer.Option(
        "paper,shaped", "--cost-forms", metavar="LIST", help="θ_cost forms: paper, shaped."
    ),
    ideal_house: bool = typer.Option(
        False, "--ideal-house", help="Simulate the house as an exact 2R1C (no mass, gains, noise)."
    ),
    references: bool = typer.Option(
        True, "--references/--no-references", help="Also run the thermostat and the oracle."
    ),
    warmup_hours: str = typer.Option("24", "--warmup-hours", metavar="H"),
    imitation_epochs: str = typer.Option("30", "--imitation-epochs", metavar="N"),
    calibration_iter: str = typer.Option(
        "200", "--calibration-iter", metavar="N", help="Iterations of initial calibration."
    ),
) -> None:
    """Fig. 2: imitation vs initial vs online calibration under a perfect model."""
    from dataclasses import replace

    from controller.experiments.calibration import CalibrationExperimentConfig
    from controller.kpis import CostWeights
    from controller.sim.learned import LearnedOptions

    try:
        n_days = _float("--days", days, 1 / 288, 366)
        if abs(n_days * 288 - round(n_days * 288)) > 1e-6:
            raise _OptionError(f"--days: must be a whole number of 5-minute steps, got {days}")
        prices = [
            _float(option, text, 0.0, 1e6)
            for option, text in (("--w-c", w_c), ("--w-e", w_e), ("--w-d", w_d))
        ]
        sweep_values = tuple(
            _float("--sweep", part, 0.0, 1e6) for part in sweep.split(",") if part.strip()
        )
        forms = tuple(f.strip() for f in cost_forms.split(",") if f.strip())
        if not forms or not set(forms) <= {"paper", "shaped"} or len(set(forms)) != len(forms):
            raise _OptionError(f"--cost-forms: expected paper and/or shaped, got {cost_forms!r}")
        warmup = _int("--warmup-hours", warmup_hours, 0, 720)
        epochs = _int("--imitation-epochs", imitation_epochs, 0, 10_000)
        iters = _int("--calibration-iter", calibration_iter, 1, 100_000)
        template = LearnedOptions()
        agent_cfg = replace(
            template.agent,
            imitation=replace(template.agent.imitation, epochs=epochs),
            calibration=replace(template.agent.calibration, max_iter=iters),
        )
        learned = replace(
            template, agent=agent_cfg, shaping=replace(template.shaping, max_iter=iters)
        )
        cfg = CalibrationExperimentConfig(
            start_day=_int("--start-day", start_day, 1, 365),
            days=n_days,
            warmup_h=float(warmup),
            weights=CostWeights(w_e=prices[1], w_c=prices[0], w_d=prices[2]),
            w_c_sweep=sweep_values,
            cost_forms=forms,
            references=references,
            ideal_house=ideal_house,
            history_days=float(_int("--history-days", history_days, 2, 365)),
            learned=learned,
        )
        year, house = _inputs(weather, house_file)
        out = _out_dir(out)
    except _OptionError as exc:
        raise _fail(exc, 2) from None
    try:
        _run_calibration(cfg, year, house, out)
    except (RuntimeError, ValueError, OSError) as exc:
        raise _fail(exc, 1) from None


def _run_calibration(cfg: Any, year: WeatherYear, house: House, out: Path) -> None:
    import torch
    from rich.console import Console

    from controller.experiments.calibration import run_calibration_experiment
    from controller.experiments.calibration_plots import (
        kpi_table_markdown,
        write_calibration_plots,
    )

    torch.set_num_threads(1)
    status = Console(stderr=True)
    with status.status("calibration experiment…") as spinner:
        result = run_calibration_experiment(
            house, year, cfg, progress=lambda label: spinner.update(f"running {label}…")
        )
    summary = {"experiment": "calibration (paper Fig. 2)", "weather": year.name}
    summary.update(result.summary())
    _write_json(out / "summary.json", summary)
    table = kpi_table_markdown(result)
    (out / "kpis.md").write_text(table, encoding="utf-8")
    write_calibration_plots(result, out)
    import pandas as pd

    for label, run in result.runs.items():
        if run.parameters:
            slug = "".join(c if c.isalnum() or c == "-" else "_" for c in label).strip("_")
            frame = pd.DataFrame(run.parameters)
            frame.to_csv(out / f"params_{slug}.csv", index=False, float_format="%.10g")
    typer.echo(table)
    typer.echo(json.dumps(summary["findings"], indent=2))
    typer.echo(f"wrote {out}/")
