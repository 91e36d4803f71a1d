"""Fig. 2 figures and the KPI table of the calibration experiment (Agg canvas, no pyplot)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from controller.experiments.calibration import CalibrationExperiment, Run
from controller.experiments.figures import save_figure
from controller.kpis import ppd_percent
from controller.sim.closed_loop import ClosedLoopResult

_DPI = 100
_COLOURS = {
    "thermostat": "0.45",
    "oracle": "k",
    "imitation": "tab:red",
    "mpc-initial": "tab:blue",
    "mpc-online": "tab:green",
}
_TABLE = (
    ("cost_usd", "cost $", "{:.2f}"),
    ("energy_kwh", "energy kWh", "{:.1f}"),
    ("backup_kwh", "backup kWh", "{:.1f}"),
    ("discomfort_degch", "discomfort °C·h", "{:.1f}"),
    ("daily_peak_sum_kw", "Σ daily peaks kW", "{:.1f}"),
    ("ppd_mean", "PPD mean %", "{:.1f}"),
)


def _colour(run: Run) -> str:
    return _COLOURS.get(run.controller, "tab:purple")


def _days(result: ClosedLoopResult) -> np.ndarray:
    return np.asarray((result.t_h - result.t_h[0]) / 24.0)


def _hourly(values: np.ndarray, per_hour: int) -> np.ndarray:
    n = values.shape[0] // per_hour
    return np.asarray(values[: n * per_hour].reshape(n, per_hour).mean(axis=1))


def plot_behaviour(experiment: CalibrationExperiment, form: str, path: Path) -> Path:
    """Temperature, power, PPD and cumulative energy of imitation, initial and online
    calibration (cost form ``form``), as in the paper's Fig. 2."""
    labels = ["imitation", f"mpc-initial ({form})", f"mpc-online ({form})"]
    runs = [experiment.runs[label] for label in labels if label in experiment.runs]
    if not runs:
        raise ValueError(f"calibration: no runs with cost form {form!r}")
    fig = Figure(figsize=(12, 3.0 * (3 + len(runs))), layout="constrained")
    axes = fig.subplots(3 + len(runs), 1, sharex=True)
    first = runs[0].result
    days = _days(first)
    per_hour = round(1.0 / first.dt_h)
    axes[0].step(days, first.target_c, where="post", color="k", ls="--", lw=1.0, label="target")
    for run in runs:
        axes[0].plot(days, run.result.t_in_c[0], color=_colour(run), lw=1.1, label=run.label)
    axes[0].set_ylabel("indoor °C")
    axes[0].legend(loc="upper right", ncols=4, fontsize="small")
    axes[0].set_title("Indoor temperature (true) against the comfort target", fontsize="medium")
    hour_days = days[:-1][::per_hour][: first.p_hp_kw.shape[1] // per_hour]
    for ax, run in zip(axes[1 : 1 + len(runs)], runs, strict=True):
        hp = _hourly(run.result.p_hp_kw[0], per_hour)
        bh = _hourly(run.result.p_bh_kw[0], per_hour)
        ax.fill_between(hour_days, 0, hp, step="post", color="tab:blue", alpha=0.7, label="HP")
        ax.fill_between(
            hour_days, hp, hp + bh, step="post", color="tab:orange", alpha=0.8, label="backup"
        )
        ax.set_ylabel("kW")
        ax.set_title(f"{run.label}: electrical power, hourly mean", fontsize="medium")
        ax.legend(loc="upper right", fontsize="small")
    ppd_ax, energy_ax = axes[1 + len(runs)], axes[2 + len(runs)]
    for run in [experiment.runs[n] for n in ("thermostat",) if n in experiment.runs] + runs:
        res = run.result
        ppd = _hourly(ppd_percent(res.t_in_c[0, 1:]), per_hour)
        style = {"color": _colour(run), "lw": 1.0 if run.controller != "thermostat" else 0.8}
        ppd_ax.plot(hour_days[: ppd.shape[0]], ppd, label=run.label, **style)
        energy = np.concatenate([[0.0], np.cumsum(res.p_hp_kw[0] + res.p_bh_kw[0]) * res.dt_h])
        energy_ax.plot(days, energy, label=f"{run.label}: {energy[-1]:.0f} kWh", **style)
    ppd_ax.set_ylabel("PPD %")
    ppd_ax.set_title(
        "Predicted percentage dissatisfied (ASHRAE 55), hourly mean", fontsize="medium"
    )
    ppd_ax.legend(loc="upper right", ncols=4, fontsize="small")
    energy_ax.set_ylabel("kWh")
    energy_ax.set_title("Cumulative electrical energy", fontsize="medium")
    energy_ax.legend(loc="upper left", fontsize="small")
    energy_ax.set_xlabel("days")
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"Imitation vs initial vs online calibration, perfect model ({form} θ_cost)")
    return save_figure(fig, path, _DPI)


def plot_daily_cost(experiment: CalibrationExperiment, path: Path) -> Path:
    """Cost ($) of each day of every run."""
    fig = Figure(figsize=(10, 4.5), layout="constrained")
    ax = fig.add_subplot()
    for run in experiment.runs.values():
        day = np.arange(1, run.daily_cost_usd.shape[0] + 1)
        dashed = "--" if "shaped" in run.label else "-"
        ax.plot(
            day, run.daily_cost_usd, dashed, marker="o", ms=3, color=_colour(run), label=run.label
        )
    ax.set_xlabel("day of the run")
    ax.set_ylabel("daily cost $ (energy + discomfort + peak)")
    ax.set_title("Daily cost of Eq. 7, closed loop")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", ncols=2)
    return save_figure(fig, path, _DPI)


def plot_sweep(experiment: CalibrationExperiment, path: Path) -> Path:
    """Energy against discomfort of initial calibration for each discomfort price."""
    fig = Figure(figsize=(7, 5), layout="constrained")
    ax = fig.add_subplot()
    for form, by_price in experiment.sweep.items():
        prices = sorted(by_price)
        discomfort = [by_price[w].kpis.discomfort_degch for w in prices]
        energy = [by_price[w].kpis.energy_kwh for w in prices]
        ax.plot(discomfort, energy, "o-", label=f"mpc-initial ({form})")
        for w, x, y in zip(prices, discomfort, energy, strict=True):
            ax.annotate(f"w_c = {w:g}", (x, y), textcoords="offset points", xytext=(5, 5))
    ax.set_xlabel("discomfort °C·h")
    ax.set_ylabel("energy kWh")
    ax.set_title("The discomfort price sets the trade-off (initial calibration)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    return save_figure(fig, path, _DPI)


def kpi_table_markdown(experiment: CalibrationExperiment) -> str:
    """The KPI table as Markdown, with the cost relative to the thermostat and oracle."""
    base = experiment.runs.get("thermostat")
    oracle = experiment.runs.get("oracle")
    header = ["controller", *(h for _, h, _ in _TABLE), "vs thermostat", "vs oracle"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for run in experiment.runs.values():
        values = run.kpis.to_dict()
        cells = [run.label, *(fmt.format(values[k]) for k, _, fmt in _TABLE)]
        for ref in (base, oracle):
            cells.append(
                f"{100 * (run.kpis.cost_usd / ref.kpis.cost_usd - 1):+.1f} %"
                if ref is not None and ref.kpis.cost_usd > 0
                else "n/a"
            )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_calibration_plots(experiment: CalibrationExperiment, out_dir: Path) -> list[Path]:
    """``calibration_<form>.png``, ``daily_cost.png`` and (with a sweep) ``wc_sweep.png``."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [
        plot_behaviour(experiment, form, out_dir / f"calibration_{form}.png")
        for form in experiment.config.cost_forms
    ]
    paths.append(plot_daily_cost(experiment, out_dir / "daily_cost.png"))
    if experiment.sweep:
        paths.append(plot_sweep(experiment, out_dir / "wc_sweep.png"))
    return paths
