"""``bldgctl train``: learn θ_state and θ_cost from a telemetry CSV by imitation (Eq. 6).

The CSV holds 5-minute telemetry, one row per sample, with the columns
``ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw`` (``ts`` ISO 8601 with a UTC offset; an
empty cell is a missing value). It is resampled to hourly means with coverage
(:mod:`controller.resample`, the same code the service uses), hours below the coverage
threshold are masked, and then:

1. a multi-start Levenberg–Marquardt system identification gives θ_state a start that
   is not a poor local minimum (``--sysid-iter 0`` skips it, as in the paper);
2. imitation learning fits θ_state and θ_cost jointly by Adam on Eq. 6 over 24-hour
   windows, with the comfort schedule as the MPC's target (``--freeze-state`` keeps the
   warm start's θ_state: the action term otherwise bends the physics toward whatever
   makes the MPC look like the existing controller, as the paper found);
3. the identifiability of every θ_state parameter is computed on the same data.

``params.json`` receives θ_state, θ_cost, the losses and the identifiability. A θ_state
outside the physical bounds (possible only with ``--param unconstrained``) is never
published: it is written as ``unpublished_theta_state`` with the violations, and the
command exits with status 3.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import typer

from service.cli.app import app
from service.core.timeutil import TimestampError, iso, parse_aware
from service.core.units import INDOOR, OUTDOOR, TemperatureKind, fahrenheit_message

if TYPE_CHECKING:  # torch and the learning library load when the command runs
    from controller.learning import HourlyData

COLUMNS = ("ts", "t_in_c", "t_out_c", "q_sol_wm2", "p_hp_kw", "p_bh_kw")
EXIT_UNPUBLISHED = 3
# Plausible ranges of one sample; outside them a value is a unit or wiring error. The
# temperatures use the service's °C ranges and °F rule (service.core.units, as ingest does): a
# value that only makes sense in °F is rejected saying so.
_TEMPERATURES: dict[str, TemperatureKind] = {"t_in_c": INDOOR, "t_out_c": OUTDOOR}
_FAHRENHEIT_ACTION = "convert the column to °C"
_RANGES = {
    "q_sol_wm2": (-50.0, 1500.0),
    "p_hp_kw": (0.0, 1000.0),
    "p_bh_kw": (0.0, 1000.0),
}
_UNITS = {"t_in_c": "°C", "t_out_c": "°C", "q_sol_wm2": "W/m²", "p_hp_kw": "kW", "p_bh_kw": "kW"}


class _InputError(Exception):
    """Bad input, printed as one line that starts with the field or option."""


def _number(option: str, text: str, low: float, high: float, *, integer: bool = False) -> float:
    try:
        value = float(text)
    except ValueError:
        raise _InputError(f"{option}: must be a number, got {text!r}") from None
    if not (math.isfinite(value) and low <= value <= high):
        raise _InputError(f"{option}: must lie in [{low:g}, {high:g}], got {text}")
    if integer and value != int(value):
        raise _InputError(f"{option}: must be an integer, got {text}")
    return value


def _check_value(name: str, value: float, line: int) -> None:
    """A finite value of column ``name`` on CSV ``line`` within its plausible range."""
    kind = _TEMPERATURES.get(name)
    if kind is not None and kind.high_c < value <= kind.fahrenheit_max:
        message = fahrenheit_message(value, kind.high_c, _FAHRENHEIT_ACTION)
        raise _InputError(f"{name}: line {line}: {message}")
    low, high = (kind.low_c, kind.high_c) if kind is not None else _RANGES[name]
    if not low <= value <= high:
        raise _InputError(
            f"{name}: line {line}: {value:g} outside [{low:g}, {high:g}] {_UNITS[name]}"
        )


def read_telemetry(path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    """Timestamps (epoch s), (N, 5) values in CSV column order and the first UTC offset (s)."""
    try:
        handle = path.open(newline="", encoding="utf-8")
    except OSError as exc:
        raise _InputError(f"--telemetry: cannot read {str(path)!r} ({exc.strerror})") from None
    with handle:
        reader = csv.DictReader(handle)
        missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise _InputError(f"--telemetry: missing column(s) {', '.join(missing)}")
        stamps: list[int] = []
        rows: list[list[float]] = []
        offset_s = 0
        for line, row in enumerate(reader, start=2):
            text = (row["ts"] or "").strip()
            try:
                stamps.append(parse_aware(text))
            except TimestampError as exc:
                raise _InputError(f"ts: line {line}: {exc} (got {text!r})") from None
            if len(stamps) == 1:
                offset = datetime.fromisoformat(text).utcoffset()
                offset_s = int(offset.total_seconds()) if offset is not None else 0
            values = []
            for name in COLUMNS[1:]:
                cell = (row[name] or "").strip()
                try:
                    value = float(cell) if cell else math.nan
                except ValueError:
                    raise _InputError(f"{name}: line {line}: not a number: {cell!r}") from None
                if math.isinf(value):
                    raise _InputError(f"{name}: line {line}: infinite value")
                if not math.isnan(value):
                    _check_value(name, value, line)
                values.append(value)
            rows.append(values)
    if not rows:
        raise _InputError("--telemetry: no data rows")
    return np.asarray(stamps, dtype=np.int64), np.asarray(rows, dtype=np.float64), offset_s


def hourly_data(
    ts: np.ndarray, values: np.ndarray, min_coverage: float
) -> tuple[HourlyData, np.ndarray]:
    """The learning data and the (H,) hour starts (epoch s) of the resampled telemetry."""
    from controller.learning import HourlyData, LearningError
    from controller.resample import resample_hourly

    series = resample_hourly(ts, values, min_coverage=min_coverage)
    channel = {name: series.channel(name) for name in COLUMNS[1:]}
    try:
        data = HourlyData.from_hourly_means(
            t_in_mean_c=channel["t_in_c"],
            t_out_c=channel["t_out_c"],
            q_sol_wm2=channel["q_sol_wm2"],
            p_hp_kw=channel["p_hp_kw"],
            p_bh_kw=channel["p_bh_kw"],
            observed=~series.missing,
        )
    except LearningError as exc:
        raise _InputError(str(exc)) from None
    usable = int(data.valid_transitions().sum())
    if usable < 25:
        raise _InputError(
            f"--telemetry: only {usable} usable hour-to-hour transitions with coverage ≥ "
            f"{min_coverage:g}; need at least 25 (one 24-hour window)"
        )
    return data, series.hour_ts


@app.command("train")
def train(
    telemetry: Path = typer.Option(..., "--telemetry", help="5-minute telemetry CSV."),
    out: Path = typer.Option(Path("params.json"), "--out", help="Where to write the result."),
    lr: str = typer.Option("0.05", "--lr", metavar="X", help="Adam learning rate."),
    lam: str = typer.Option("1.0", "--lam", metavar="X", help="λ of Eq. 6 (action weight)."),
    epochs: str = typer.Option("50", "--epochs", metavar="N", help="Imitation epochs."),
    param: str = typer.Option("bounded", "--param", help="bounded or unconstrained (paper's)."),
    p_hp_max_kw: str = typer.Option("3.0", "--p-hp-max-kw", metavar="KW", help="HP maximum."),
    p_bh_max_kw: str = typer.Option("3.0", "--p-bh-max-kw", metavar="KW", help="Backup maximum."),
    day_c: str = typer.Option("21", "--day-c", metavar="C", help="Target 06:00–22:00, °C."),
    night_c: str = typer.Option("18", "--night-c", metavar="C", help="Target otherwise, °C."),
    min_coverage: str = typer.Option("0.75", "--min-coverage", metavar="F", help="Hour kept."),
    sysid_iter: str = typer.Option("30", "--sysid-iter", metavar="N", help="LM warm start."),
    freeze_state: bool = typer.Option(
        False, "--freeze-state", help="Keep the warm-start θ_state; imitation learns θ_cost only."
    ),
) -> None:
    """Learn θ_state and θ_cost from telemetry; write them with losses and identifiability."""
    try:
        if param not in ("bounded", "unconstrained"):
            raise _InputError(f"--param: expected bounded or unconstrained, got {param!r}")
        coverage = _number("--min-coverage", min_coverage, 0.0, 1.0)
        options: dict[str, Any] = {
            "lr": _number("--lr", lr, 1e-9, 10.0),
            "lam": _number("--lam", lam, 0.0, 1e9),
            "epochs": int(_number("--epochs", epochs, 0, 100_000, integer=True)),
            "p_hp_max_kw": _number("--p-hp-max-kw", p_hp_max_kw, 1e-3, 1e3),
            "p_bh_max_kw": _number("--p-bh-max-kw", p_bh_max_kw, 1e-3, 1e3),
            "day_c": _number("--day-c", day_c, 5.0, 35.0),
            "night_c": _number("--night-c", night_c, 5.0, 35.0),
            "min_coverage": coverage,
            "sysid_iter": int(_number("--sysid-iter", sysid_iter, 0, 10_000, integer=True)),
            "param": param,
            "freeze_state": freeze_state,
        }
        if freeze_state and options["sysid_iter"] == 0:
            raise _InputError("--freeze-state: needs the warm start (--sysid-iter > 0)")
        ts, values, offset_s = read_telemetry(telemetry)
        data, hour_ts = hourly_data(ts, values, coverage)
        document, published = run_training(data, hour_ts, offset_s, options)
    except _InputError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    try:
        out.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    except OSError as exc:
        typer.echo(f"error: --out: cannot write {str(out)!r} ({exc.strerror})", err=True)
        raise typer.Exit(1) from None
    if not published:
        violations = "; ".join(document["violations"])
        typer.echo(f"error: θ_state not published, outside physical bounds: {violations}", err=True)
        raise typer.Exit(EXIT_UNPUBLISHED)
    print(f"wrote {out}", file=sys.stdout)


def run_training(
    data: HourlyData, hour_ts: np.ndarray, offset_s: int, options: dict[str, Any]
) -> tuple[dict[str, Any], bool]:
    """Warm start, imitation and identifiability; the params.json document and whether
    θ_state may be published (it lies inside the physical bounds)."""
    import torch
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from controller.learning import (
        ImitationConfig,
        LearningError,
        SysIdConfig,
        fit_state_multistart,
        identifiability,
        imitate,
        initial_cost_guess,
        predict,
    )
    from controller.learning.planning import RewardWeights
    from controller.model.params import STATE_UNITS, BoundedParameterisation
    from controller.model.schedule import ComfortSchedule

    local_h = ((hour_ts + offset_s) % 86_400) / 3600.0
    schedule = ComfortSchedule.day_night(options["day_c"], options["night_c"])
    target = torch.as_tensor(schedule.at_hours(local_h), dtype=torch.float64)[None]
    u_max = torch.tensor([[options["p_hp_max_kw"], options["p_bh_max_kw"]]], dtype=torch.float64)
    kind = options["param"]
    status = Console(stderr=True)
    try:
        if options["sysid_iter"] > 0:
            status.print("system identification (multi-start Levenberg–Marquardt)…")
            warm = fit_state_multistart(
                data, SysIdConfig(optimizer="lm", epochs=options["sysid_iter"], kind=kind)
            )
            init = warm.params
        else:
            init = BoundedParameterisation().to_params(torch.zeros(1, 6, dtype=torch.float64))
        cfg = ImitationConfig(
            lr=options["lr"], lam=options["lam"], epochs=options["epochs"], kind=kind
        )
        with Progress(
            TextColumn("[bold]imitation"),
            BarColumn(),
            TextColumn("{task.completed}/{task.total} epochs"),
            TextColumn("{task.description}"),
            TimeElapsedColumn(),
            console=status,
        ) as bar:
            task = bar.add_task("", total=cfg.epochs)

            def progress(epoch: int, l_state: torch.Tensor, l_action: torch.Tensor) -> None:
                text = f"L_state {float(l_state[0]):.4g} °C²  L_action {float(l_action[0]):.4g} kW²"
                bar.update(task, completed=epoch, description=text)

            result = imitate(
                data,
                target,
                u_max,
                init,
                initial_cost_guess(RewardWeights(), u_max),
                cfg,
                on_epoch=progress,
            )
        ident = identifiability(result.params, data)
        one_step = float(predict(result.params, data, 1).mse()[0])
    except LearningError as exc:
        raise _InputError(str(exc)) from None

    losses = {
        "state_multi_step_c2": float(result.loss_state[-1, 0]),
        "state_one_step_c2": one_step,
        "action_kw2": float(result.loss_action[-1, 0]),
        "total": float(result.loss_total[-1, 0]),
        "lam": options["lam"],
        "history": {
            "state_c2": result.loss_state[:, 0].tolist(),
            "action_kw2": result.loss_action[:, 0].tolist(),
        },
    }
    table = Table(title="final losses")
    table.add_column("loss")
    table.add_column("value", justify="right")
    table.add_row("L_state, 24 h rollout (°C²)", f"{losses['state_multi_step_c2']:.4g}")
    table.add_row("L_state, one step (°C²)", f"{one_step:.4g}")
    table.add_row("L_action (kW²)", f"{losses['action_kw2']:.4g}")
    table.add_row(f"Eq. 6 total (λ = {options['lam']:g})", f"{losses['total']:.4g}")
    console = Console() if sys.stdout.isatty() else Console(width=120)
    console.print(table)
    console.print(ident.summary())

    published = bool(result.within_bounds[0])
    theta_state = result.params.to_dicts()[0]
    observed = data.mask[0]
    document = {
        "theta_state": theta_state if published else None,
        "theta_cost": result.cost.to_dicts()[0],
        "units": {**STATE_UNITS, "O": "1/°C²", "R1": "1/kW²", "R2": "1/kW²"},
        "published": published,
        "violations": result.violations[0],
        "losses": losses,
        "identifiability": ident.to_json()[0],
        "identifiability_summary": ident.summary(),
        "data": {
            "start": iso(int(hour_ts[0])),
            "end": iso(int(hour_ts[-1]) + 3600),
            "hours": int(observed.numel()),
            "observed_hours": int(observed.sum()),
            "windows": int(result.windows[0]),
        },
        "options": options,
    }
    if not published:
        document["unpublished_theta_state"] = theta_state
    return _jsonable(document), published


def _jsonable(value: Any) -> Any:
    """Floats that JSON can carry: NaN and ±inf become None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value
