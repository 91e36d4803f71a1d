"""Parameter trajectories of a learned controller: each θ_state parameter against its
physical bounds (and, in simulation, its true value), and θ_cost on a log scale.

Input is :meth:`controller.sim.learned.LearnedMpcController.trajectory`: one row
per hour with the columns of :data:`~controller.model.params.STATE_NAMES` and
:data:`~controller.model.params.COST_NAMES`, ``<name>_low``/``<name>_high`` bounds and optional
``<name>_true`` values.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from controller.experiments.figures import save_figure
from controller.model.params import COST_NAMES, STATE_NAMES, STATE_UNITS

_DPI = 100
_COST_UNITS = {"O": "1/°C²", "R1": "1/kW²", "R2": "1/kW²"}


def plot_parameters(frame: pd.DataFrame, path: Path, title: str = "") -> Path:
    """Nine panels (six θ_state, three θ_cost) over the days of the run; writes ``path``."""
    if frame.empty:
        raise ValueError("parameters: no rows to plot")
    days = (frame["t_h"].to_numpy() - float(frame["t_h"].iloc[0])) / 24.0
    fig = Figure(figsize=(12, 9), layout="constrained")
    axes = fig.subplots(3, 3, sharex=True)
    for j, name in enumerate(STATE_NAMES):
        ax = axes[j // 3, j % 3]
        values = frame[name].to_numpy(dtype=float)
        low, high = float(frame[f"{name}_low"].iloc[0]), float(frame[f"{name}_high"].iloc[0])
        ax.axhspan(low, high, color="tab:green", alpha=0.08, label="physical bounds")
        ax.plot(days, values, color="tab:blue", lw=1.5, label="in use")
        if f"{name}_true" in frame:
            ax.axhline(
                float(frame[f"{name}_true"].iloc[0]), color="k", ls="--", lw=1.2, label="true"
            )
        shown = values[np.isfinite(values)]
        if f"{name}_true" in frame:
            shown = np.append(shown, float(frame[f"{name}_true"].iloc[0]))
        # Zoom on the trajectory (and the true value), never wider than the bounds.
        lo_v, hi_v = float(shown.min()), float(shown.max())
        pad = max(0.15 * (hi_v - lo_v), 0.02 * (high - low))
        margin = 0.02 * (high - low)
        ax.set_ylim(max(low - margin, lo_v - pad), min(high + margin, hi_v + pad))
        ax.set_title(f"{name} ({STATE_UNITS[name]}), bounds [{low:g}, {high:g}]", fontsize="medium")
    for j, name in enumerate(COST_NAMES):
        ax = axes[2, j]
        ax.plot(days, frame[name].to_numpy(dtype=float), color="tab:purple", lw=1.5)
        ax.set_yscale("log")
        ax.set_title(f"θ_cost {name} ({_COST_UNITS[name]})", fontsize="medium")
        ax.set_xlabel("days")
    for ax in axes.ravel():
        ax.grid(True, alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=3, frameon=False)
    if title:
        fig.suptitle(title)
    return save_figure(fig, path, _DPI)
