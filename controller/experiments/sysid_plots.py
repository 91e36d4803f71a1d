"""Fig. 1 figures: SysID loss, state loss and each θ_state parameter over the online hours.

Drawn on matplotlib's Agg canvas directly (no pyplot state), one PNG per parameterisation.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from controller.experiments.figures import save_figure
from controller.experiments.sysid import SysIdExperiment, SysIdRun
from controller.model.params import STATE_NAMES, STATE_UNITS

_DPI = 100
_STYLE = {
    "imitation": {"color": "tab:blue", "lw": 1.8},
    "imitation+exploration": {"color": "tab:orange", "lw": 1.8},
}
_SEED = {"color": "0.55", "lw": 0.9, "alpha": 0.8}


def _lines(ax: Axes, days: np.ndarray, run: SysIdRun, values: np.ndarray) -> None:
    seed_labelled = False
    for c, name in enumerate(run.conditions):
        if name in _STYLE:
            ax.plot(days, values[:, c], label=name, **_STYLE[name])  # type: ignore[arg-type]
        else:
            label = "random seeds" if not seed_labelled else None
            ax.plot(days, values[:, c], label=label, **_SEED)  # type: ignore[arg-type]
            seed_labelled = True


def plot_sysid_run(experiment: SysIdExperiment, kind: str, path: Path) -> Path:
    """L_SysID, L_state and the six parameters (true value dashed, bounds shaded)."""
    run = experiment.runs[kind]
    days = (experiment.t_h - experiment.t_h[0]) / 24.0
    fig = Figure(figsize=(12, 11), layout="constrained")
    axes = fig.subplots(4, 2, sharex=True)
    ax = axes[0, 0]
    _lines(ax, days, run, np.maximum(run.l_sysid, 1e-12))
    ax.set_yscale("log")
    ax.set_title("L_SysID (range-normalised parameter error)", fontsize="medium")
    ax = axes[0, 1]
    _lines(ax, days, run, np.maximum(run.l_state, 1e-12))
    ax.set_yscale("log")
    ax.set_title("L_state: one-step MSE on the last window (°C²)", fontsize="medium")
    for j, name in enumerate(STATE_NAMES):
        ax = axes[1 + j // 2, j % 2]
        low, high = experiment.bounds.ranges[name]
        values = run.theta[:, :, j]
        finite = values[np.isfinite(values)]
        ax.axhspan(low, high, color="tab:green", alpha=0.08, label="physical bounds")
        ax.axhline(low, color="tab:green", lw=0.8, alpha=0.6)
        ax.axhline(high, color="tab:green", lw=0.8, alpha=0.6)
        _lines(ax, days, run, values)
        ax.axhline(experiment.theta_true[j], color="k", ls="--", lw=1.2, label="true value")
        span_low = min(low, float(finite.min())) if finite.size else low
        span_high = max(high, float(finite.max())) if finite.size else high
        pad = 0.05 * (span_high - span_low)
        ax.set_ylim(span_low - pad, span_high + pad)
        ax.set_title(f"{name} ({STATE_UNITS[name]})", fontsize="medium")
    for ax in axes[-1]:
        ax.set_xlabel("days of online learning")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
    handles, labels = axes[1, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=5, frameon=False)
    fig.suptitle(
        f"Online system identification, {kind} parameterisation "
        f"(simulated 2R1C, true parameters dashed)"
    )
    return save_figure(fig, path, _DPI)


def write_sysid_plots(experiment: SysIdExperiment, out_dir: Path) -> list[Path]:
    """``sysid_<kind>.png`` for every parameterisation that was run."""
    out_dir.mkdir(parents=True, exist_ok=True)
    return [plot_sysid_run(experiment, k, out_dir / f"sysid_{k}.png") for k in experiment.runs]
