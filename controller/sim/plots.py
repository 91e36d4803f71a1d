"""PNG plots of closed-loop runs: indoor temperature, heating power and cumulative cost.

Figures are drawn on matplotlib's Agg canvas directly (``Figure`` + ``FigureCanvasAgg``),
so importing or calling this module never touches pyplot's global state or the backend.
Several runs (one per controller) share each figure for a side-by-side comparison.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib.dates as mdates
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from controller.kpis import CostWeights, cumulative_cost
from controller.sim.closed_loop import ClosedLoopResult

_COLOURS = ("tab:blue", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive")
_DPI = 120


def _local_times(result: ClosedLoopResult) -> np.ndarray:
    # Wall-clock times of the weather file's standard time, without the offset, for the axis.
    return np.asarray(result.ts.tz_localize(None).to_pydatetime())


def _format_time_axis(ax: Axes, result: ClosedLoopResult) -> None:
    locator = mdates.AutoDateLocator()
    ax.xaxis.set_major_locator(locator)
    ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(locator))
    offset = result.ts[0].strftime("%z")
    ax.set_xlabel(f"local standard time (UTC{offset[:3]}:{offset[3:]})")
    ax.grid(True, alpha=0.3)


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=_DPI)
    return path


def _temperature_panel(
    ax: Axes, results: Sequence[ClosedLoopResult], house: int, steps: slice
) -> None:
    first = results[0]
    times = _local_times(first)[steps]
    ax.step(
        times, first.target_c[steps], where="post", color="tab:red", ls="--", lw=1.5, label="target"
    )
    for colour, result in zip(_COLOURS, results, strict=False):
        ax.plot(
            times,
            result.t_in_c[house, steps],
            color=colour,
            lw=1.2,
            label=f"indoor, {result.controller}",
        )
    ax.set_ylabel("indoor temperature (°C)")
    outdoor = ax.twinx()
    outdoor.plot(
        times[:-1],
        first.t_out_c[steps][: len(times) - 1],
        color="0.6",
        lw=0.8,
        label="outdoor (right axis)",
    )
    outdoor.set_ylabel("outdoor (°C)", color="0.4")
    _format_time_axis(ax, first)


def plot_temperature(results: Sequence[ClosedLoopResult], path: Path, house: int = 0) -> Path:
    """Indoor temperature of each run with the comfort target and the outdoor temperature.

    Runs longer than three days get a second panel zoomed on their first two days.
    """
    first = results[0]
    per_day = round(24.0 / first.dt_h)
    zoom = first.t_h.shape[0] > 3 * per_day
    fig = Figure(figsize=(12, 7.5 if zoom else 4.8), layout="constrained")
    axes = fig.subplots(2 if zoom else 1, 1, squeeze=False)[:, 0]
    _temperature_panel(axes[0], results, house, slice(None))
    axes[0].set_title("Indoor temperature against the comfort target")
    if zoom:
        _temperature_panel(axes[1], results, house, slice(0, 2 * per_day + 1))
        axes[1].set_title("The first two days", fontsize="medium")
    handles, labels = axes[0].get_legend_handles_labels()
    more_h, more_l = fig.axes[-1].get_legend_handles_labels()
    fig.legend(
        handles + more_h,
        labels + more_l,
        loc="outside lower center",
        ncols=6,
        fontsize="small",
        frameon=False,
    )
    return _save(fig, path)


def plot_power(results: Sequence[ClosedLoopResult], path: Path, house: int = 0) -> Path:
    """Stacked heat-pump and backup electrical power, hourly means, one panel per run."""
    fig = Figure(figsize=(12, 2.2 + 2.0 * len(results)), layout="constrained")
    axes = fig.subplots(len(results), 1, sharex=True, sharey=True, squeeze=False)[:, 0]
    for ax, result in zip(axes, results, strict=True):
        per_hour = round(1.0 / result.dt_h)
        n_hours = result.p_hp_kw.shape[1] // per_hour
        hp = result.p_hp_kw[house, : n_hours * per_hour].reshape(n_hours, per_hour).mean(axis=1)
        bh = result.p_bh_kw[house, : n_hours * per_hour].reshape(n_hours, per_hour).mean(axis=1)
        edges = _local_times(result)[::per_hour][: n_hours + 1]
        ax.stairs(hp, edges, fill=True, color="tab:blue", alpha=0.8, label="heat pump")
        ax.stairs(
            hp + bh,
            edges,
            baseline=hp,
            fill=True,
            color="tab:orange",
            alpha=0.8,
            label="backup heater",
        )
        ax.set_ylabel("power (kW)")
        ax.set_title(f"{result.controller}: electrical power, hourly mean", fontsize="medium")
        ax.legend(loc="upper right", fontsize="small")
        _format_time_axis(ax, result)
    for ax in axes[:-1]:
        ax.set_xlabel("")
    return _save(fig, path)


def plot_cumulative_cost(
    results: Sequence[ClosedLoopResult], weights: CostWeights, path: Path, house: int = 0
) -> Path:
    """Running cost of Eq. 7 (energy + discomfort + daily peaks) of each run.

    Parameters
    ----------
    results:
        The closed-loop runs.
    weights:
        The Eq. 7 prices.
    path:
        The PNG file to write.
    house:
        Index of the house in the runs.
    """
    fig = Figure(figsize=(12, 4.2), layout="constrained")
    ax = fig.add_subplot()
    for colour, result in zip(_COLOURS, results, strict=False):
        cost = cumulative_cost(result, weights, house)
        ax.plot(
            _local_times(result),
            cost,
            color=colour,
            lw=1.5,
            label=f"{result.controller}: \\${cost[-1]:.2f}",
        )
    ax.set_ylabel("cumulative cost (\\$)")
    ax.set_title(
        f"Cumulative cost: w_e·energy + w_c·discomfort + w_d·daily peaks "
        f"(w_c = {weights.w_c:g} \\$/°C·h, w_d = {weights.w_d:g} \\$/kW)"
    )
    ax.legend(loc="upper left")
    _format_time_axis(ax, results[0])
    return _save(fig, path)


def write_plots(
    results: Sequence[ClosedLoopResult], weights: CostWeights, out_dir: Path, house: int = 0
) -> list[Path]:
    """Write ``temperature.png``, ``power.png`` and ``cost.png`` into ``out_dir``.

    Parameters
    ----------
    results:
        The closed-loop runs.
    weights:
        The Eq. 7 prices.
    out_dir:
        The folder to write into.
    house:
        Index of the house in the runs.
    """
    if not results:
        raise ValueError("results: need at least one run to plot")
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        plot_temperature(results, out_dir / "temperature.png", house),
        plot_power(results, out_dir / "power.png", house),
        plot_cumulative_cost(results, weights, out_dir / "cost.png", house),
    ]
