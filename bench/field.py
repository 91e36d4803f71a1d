"""Field-grade matrix (issue #17): houses × climates × tariffs × gateways, field conditions on.

Every cell runs ``--history-days`` of thermostat history, then ``--days`` under bldgctl —
the service's hourly agent (:class:`controller.sim.learned.LearnedMpcController`,
``mpc-online``: the API's default online calibration) in process, or with ``--path api``
the daemon itself through its REST API (``bench/closed_loop.py``; Eq. 7 tariff only) —
and compares it with the PI thermostat (the same field conditions: its noisy sensor; an
outage changes nothing for it) and the LP oracle (true model, true weather, true state:
perfect information) on the same house and weather. It prints cost, energy, backup
energy, discomfort, minimum indoor temperature and fallback hours for each, and the goals:

* cheaper than the thermostat;
* within 20 % of the oracle's cost (10 % with the Eq. 7 defaults);
* the indoor temperature never below ``min_indoor_c`` − 0.5 °C (``--min-indoor-c``, 16);
* fallback in under 2 % of the hours outside gateway outages (in process: the hours in
  which the agent's guard says it would fall back, ``update_state(...).fallback``).

Axes (each a comma-separated subset):

* ``--houses``: ``example`` (the shipped example house; the controller's model is one
  node), ``two-node``, ``heavy-two-node`` (``controller/data/``);
* ``--climates``: ``mild`` (Greensboro TMY3, pvlib, days 11–24), ``cold`` (Aurora CO
  TMY3 EPW, days 1–14, history from 18 December), ``severe`` (Stockholm Arlanda IWEC EPW,
  days 15–28: mean −6.6 °C, nights to −17 °C); the EPW files are read from
  ``--weather-dir`` (default: ``shared/weather`` beside the checkout);
* ``--tariffs``: ``eq7`` (w_e 0.15 $/kWh, w_c 0.2 $/°C·h, w_d 0.8 $/kW), ``energy``
  (w_d = 0), ``tou`` (day-night prices of the same mean, w_d = 0);
* ``--gateways``: ``setpoint``, ``power``.

Cells run in ``--jobs`` processes; progress goes to stderr, the table to stdout, every
figure to ``--json``.

    .venv/bin/python bench/field.py --houses two-node --climates severe --tariffs eq7 \\
        --gateways setpoint,power --jobs 2 --json field.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

HOUSES = ("example", "two-node", "heavy-two-node")
CLIMATES: dict[str, tuple[str, int]] = {
    "mild": ("greensboro", 11),
    "cold": ("USA_CO_Aurora-Buckley.Field.ANGB.724695_TMY3.epw", 1),
    "severe": ("SWE_Stockholm.Arlanda.024600_IWEC.epw", 15),
}
TARIFFS = ("eq7", "energy", "tou")
GATEWAYS = ("setpoint", "power")
KPI_KEYS = ("cost_usd", "energy_kwh", "backup_kwh", "discomfort_degch", "t_min_c")
_ROOT = Path(__file__).resolve().parents[1]
# ``shared/weather`` beside the checkout (or a worktree's checkout two levels down), or in it.
WEATHER_DIRS = [_ROOT.parent / "shared" / "weather", _ROOT.parents[1] / "shared" / "weather",
                _ROOT / "shared" / "weather"]  # fmt: skip
DEFAULT_WEATHER_DIR = next((d for d in WEATHER_DIRS if d.is_dir()), WEATHER_DIRS[0])


@dataclass(frozen=True)
class Cell:
    house: str
    climate: str
    tariff: str
    gateway: str

    @property
    def label(self) -> str:
        return f"{self.house}/{self.climate}/{self.tariff}/{self.gateway}"


def _weights(tariff: str) -> Any:
    from controller.kpis import CostWeights
    from controller.sim.tariffs import load_tariff

    if tariff == "eq7":
        return CostWeights(w_e=0.15, w_c=0.2, w_d=0.8)
    if tariff == "energy":
        return CostWeights(w_e=0.15, w_c=0.2, w_d=0.0)
    return CostWeights(w_e=load_tariff("day-night", 0.15), w_c=0.2, w_d=0.0)


def _weather_source(climate: str, weather_dir: Path) -> str:
    name, _ = CLIMATES[climate]
    return name if not name.endswith(".epw") else str(weather_dir / name)


def run_cell(cell: Cell, opts: dict[str, Any]) -> dict[str, Any]:
    """One cell, in process: thermostat, oracle and bldgctl; JSON-ready figures."""
    import torch

    torch.set_num_threads(1)
    from controller.kpis import compute_kpis
    from controller.sim.closed_loop import Environment, run_closed_loop
    from controller.sim.controllers import build_controller
    from controller.sim.field import FieldConditions, FieldEnvironment
    from controller.sim.house import load_house
    from controller.sim.learned import LearnedOptions, build_learned_controller
    from controller.sim.simulator import TrueHouse
    from controller.sim.weather import load_weather

    started = time.perf_counter()
    house = load_house(cell.house)
    weather = load_weather(_weather_source(cell.climate, Path(opts["weather_dir"])))
    start_day, days = CLIMATES[cell.climate][1], float(opts["days"])
    weights = _weights(cell.tariff)
    conditions = (
        FieldConditions.on(int(opts["seed"]), cell.gateway)  # type: ignore[arg-type]
        if opts["field"]
        else FieldConditions(gateway=cell.gateway)  # type: ignore[arg-type]
    )
    env = FieldEnvironment(weather, house.schedule, field=conditions)
    perfect = Environment(weather, house.schedule)
    truth = TrueHouse.from_houses([house])
    out: dict[str, Any] = {"cell": cell.__dict__, "field": conditions.describe()}
    results = {}
    for name in ("thermostat", "oracle", "bldgctl"):
        t0 = time.perf_counter()
        if name == "bldgctl":
            options = LearnedOptions(history_days=float(opts["history_days"]))
            ctrl: Any = build_learned_controller(
                "mpc-online", [house], truth, env, weights, options
            )
            run_env: Any = env
        else:
            run_env = perfect if name == "oracle" else env
            ctrl = build_controller(name, [house], truth, run_env, weights)
        result = run_closed_loop(truth, run_env, ctrl, start_day, days, warmup_h=24.0)
        kpis = compute_kpis(result, weights).to_dict()
        row: dict[str, Any] = {k: float(kpis[k]) for k in KPI_KEYS}
        row["wall_s"] = time.perf_counter() - t0
        row["fallback_hours"] = 0
        if name == "bldgctl":
            t_start = float(result.t_h[0])
            stats = result.field_stats
            cut = {h for h in stats.outage_hours_h if h >= t_start}
            frame = ctrl.trajectory()
            frame = frame[frame["t_h"] >= t_start]
            flags = frame["fallback"].fillna(False).astype(bool) if "fallback" in frame else None
            fell = 0 if flags is None else int(sum(
                bool(f) for f, h in zip(flags, frame["t_h"], strict=True) if h not in cut
            ))  # fmt: skip
            row.update(
                fallback_hours=fell, outage_hours=len(cut),
                hours_outside_outages=round(24 * days) - len(cut),
                gateway_steps=dict(stats.steps),
                setpoint_modes=stats.setpoint_modes(t_start),
            )  # fmt: skip
        results[name] = row
        out["t_out_mean_c"] = float(result.t_out_c.mean())
        out["t_out_min_c"] = float(result.t_out_c.min())
        print(f"  {cell.label}: {name} done in {row['wall_s']:.0f} s", file=sys.stderr, flush=True)
    out["controllers"] = results
    out["wall_s"] = time.perf_counter() - started
    out["goals"] = goals(cell, results, float(opts["min_indoor_c"]))
    return out


def goals(cell: Cell, rows: dict[str, dict[str, Any]], min_indoor_c: float) -> dict[str, bool]:
    """The issue's goals for one cell."""
    ours, base, best = (rows[n]["cost_usd"] for n in ("bldgctl", "thermostat", "oracle"))
    limit = 0.10 if cell.tariff == "eq7" else 0.20
    b = rows["bldgctl"]
    hours = max(int(b.get("hours_outside_outages", 1)), 1)
    return {
        "cheaper than the thermostat": ours < base,
        f"within {100 * limit:.0f} % of the oracle": ours <= (1 + limit) * best,
        f"indoor never below {min_indoor_c - 0.5:g} °C": b["t_min_c"] >= min_indoor_c - 0.5,
        "fallback < 2 % of the hours outside outages": b["fallback_hours"] / hours < 0.02,
    }


def run_cell_api(cell: Cell, opts: dict[str, Any]) -> dict[str, Any]:
    """One cell through the REST API (bench/closed_loop.py); Eq. 7 tariff only."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import closed_loop

    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "cell.json"
        argv = ["--house", cell.house, "--weather",
                _weather_source(cell.climate, Path(opts["weather_dir"])),
                "--start-day", str(CLIMATES[cell.climate][1]), "--days", str(int(opts["days"])),
                "--history-days", str(int(opts["history_days"])), "--gateway", cell.gateway,
                "--json", str(path)] + (["--field", "--field-seed", str(opts["seed"])]
                                        if opts["field"] else [])  # fmt: skip
        closed_loop.main(argv)
        fig = json.loads(path.read_text())
    names = {"closed loop": "bldgctl", "thermostat": "thermostat", "oracle": "oracle"}
    rows = {
        names[n]: {k: float(v[k]) for k in KPI_KEYS} | {"fallback_hours": 0}
        for n, v in fig["kpis"].items()
    }
    after = int(fig["hours"]) - int(fig["hours_before_first_mpc"]) - int(fig["outage_hours"])
    rows["bldgctl"].update(
        fallback_hours=round(fig["fallback_share_after_initial_fit"] * max(after, 0)),
        outage_hours=fig["outage_hours"], hours_outside_outages=max(after, 1),
        gateway_steps=fig["gateway_steps"],
    )  # fmt: skip
    out = {"cell": cell.__dict__, "field": fig["field"], "controllers": rows, "path": "api"}
    out["wall_s"] = time.perf_counter() - started
    out["goals"] = goals(cell, rows, float(opts["min_indoor_c"]))
    return out


def _axis(text: str, known: tuple[str, ...] | list[str], option: str) -> list[str]:
    values = [v.strip() for v in text.split(",") if v.strip()]
    bad = [v for v in values if v not in known]
    if bad or not values:
        raise SystemExit(f"error: {option}: expected a subset of {','.join(known)}, got {text!r}")
    return values


def table(cells: list[dict[str, Any]]) -> str:
    """One line per cell and controller, with the cost ratios and the goals."""
    head = (f"{'cell':<40}{'controller':>11}{'cost $':>9}{'energy kWh':>11}{'backup kWh':>11}"
            f"{'disc. °C·h':>11}{'T min °C':>9}{'fallback h':>11}")  # fmt: skip
    lines = [head]
    for c in cells:
        cell = "/".join(c["cell"][k] for k in ("house", "climate", "tariff", "gateway"))
        for name in ("bldgctl", "thermostat", "oracle"):
            r = c["controllers"][name]
            lines.append(
                f"{cell if name == 'bldgctl' else '':<40}{name:>11}{r['cost_usd']:>9.2f}"
                f"{r['energy_kwh']:>11.1f}{r['backup_kwh']:>11.1f}{r['discomfort_degch']:>11.1f}"
                f"{r['t_min_c']:>9.2f}{r['fallback_hours']:>11}"
            )
        rows = c["controllers"]
        ours = rows["bldgctl"]["cost_usd"]
        vs_t = 100 * (ours / rows["thermostat"]["cost_usd"] - 1)
        vs_o = 100 * (ours / rows["oracle"]["cost_usd"] - 1)
        met = ", ".join(f"{'met' if ok else 'MISSED'}: {g}" for g, ok in c["goals"].items())
        lines.append(f"{'':<40}vs thermostat {vs_t:+.1f} %, vs oracle {vs_o:+.1f} %; "
                     f"{c['wall_s']:.0f} s; {met}")  # fmt: skip
    return "\n".join(lines)


def markdown(cells: list[dict[str, Any]]) -> str:
    """The cells as a Markdown table (docs/experiments.md): bldgctl against both baselines."""
    lines = [
        "| house | climate | tariff | gateway | cost $ (thermostat / oracle) | vs thermostat "
        "| vs oracle | energy kWh | backup kWh | discomfort °C·h | T min °C (thermostat) "
        "| fallback h (outage h) | goals met | wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cells:
        r, t, o = (c["controllers"][n] for n in ("bldgctl", "thermostat", "oracle"))
        met = sum(c["goals"].values())
        lines.append(
            f"| {c['cell']['house']} | {c['cell']['climate']} | {c['cell']['tariff']} "
            f"| {c['cell']['gateway']} | {r['cost_usd']:.2f} ({t['cost_usd']:.2f} / "
            f"{o['cost_usd']:.2f}) | {100 * (r['cost_usd'] / t['cost_usd'] - 1):+.1f} % "
            f"| {100 * (r['cost_usd'] / o['cost_usd'] - 1):+.1f} % | {r['energy_kwh']:.0f} "
            f"| {r['backup_kwh']:.1f} | {r['discomfort_degch']:.1f} | {r['t_min_c']:.2f} "
            f"({t['t_min_c']:.2f}) | {r['fallback_hours']} ({r.get('outage_hours', 0)}) "
            f"| {met}/{len(c['goals'])} | {c['wall_s']:.0f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--houses", default=",".join(HOUSES))
    parser.add_argument("--climates", default=",".join(CLIMATES))
    parser.add_argument("--tariffs", default=",".join(TARIFFS))
    parser.add_argument("--gateways", default=",".join(GATEWAYS))
    parser.add_argument("--days", type=float, default=14.0, help="Days under bldgctl.")
    parser.add_argument("--history-days", type=float, default=14.0)
    parser.add_argument("--seed", type=int, default=0, help="Seed of the field faults.")
    parser.add_argument("--no-field", dest="field", action="store_false",
                        help="Field conditions off (the gateway mode stays).")  # fmt: skip
    parser.add_argument("--min-indoor-c", type=float, default=16.0)
    parser.add_argument("--path", choices=("inprocess", "api"), default="inprocess")
    parser.add_argument("--jobs", type=int, default=1, help="Cells run in parallel.")
    parser.add_argument("--weather-dir", type=Path, default=DEFAULT_WEATHER_DIR)
    parser.add_argument("--json", type=Path, default=None, help="Also write every figure here.")
    parser.add_argument(
        "--markdown", type=Path, default=None, help="Also write the cells as a Markdown table."
    )
    parser.add_argument(
        "--from-json", type=Path, nargs="+", default=None, metavar="JSON",
        help="Print (and --markdown) the cells of earlier --json files instead of running.",
    )  # fmt: skip
    args = parser.parse_args(argv)
    if args.from_json:
        earlier = [c for p in args.from_json for c in json.loads(p.read_text())["cells"]]
        print(table(earlier))
        if args.markdown is not None:
            args.markdown.write_text(markdown(earlier) + "\n")
        return 0
    cells = [
        Cell(h, c, t, g)
        for h in _axis(args.houses, HOUSES, "--houses")
        for c in _axis(args.climates, list(CLIMATES), "--climates")
        for t in _axis(args.tariffs, TARIFFS, "--tariffs")
        for g in _axis(args.gateways, GATEWAYS, "--gateways")
    ]
    if args.path == "api" and any(c.tariff != "eq7" for c in cells):
        raise SystemExit("error: --path api: only the eq7 tariff (bench/closed_loop.py's prices)")
    opts = {k: getattr(args, k) for k in ("days", "history_days", "seed", "field", "min_indoor_c")}
    opts["weather_dir"] = str(args.weather_dir)
    for climate in {c.climate for c in cells}:
        source = _weather_source(climate, args.weather_dir)
        if source.endswith(".epw") and not Path(source).is_file():
            raise SystemExit(f"error: --weather-dir: no {Path(source).name} in {args.weather_dir}")
    worker = run_cell_api if args.path == "api" else run_cell
    print(f"{len(cells)} cells, {args.jobs} at a time ({args.path})", file=sys.stderr)
    started = time.perf_counter()
    done: list[dict[str, Any]] = []
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = {pool.submit(worker, cell, opts): cell for cell in cells}
        for future in as_completed(futures):
            result = future.result()
            done.append(result)
            if args.json is not None:  # after every cell: a run cut short keeps its cells
                partial = {"argv": sys.argv[1:] if argv is None else argv, "options": opts,
                           "cells": done, "complete": False}  # fmt: skip
                args.json.write_text(json.dumps(partial, indent=2) + "\n")
            print(f"[{len(done)}/{len(cells)}] {futures[future].label} in "
                  f"{result['wall_s']:.0f} s", file=sys.stderr, flush=True)  # fmt: skip
    order = {c.label: i for i, c in enumerate(cells)}
    done.sort(key=lambda r: order[Cell(**r["cell"]).label])
    print(table(done))
    all_met = all(all(c["goals"].values()) for c in done)
    print(f"{sum(all(c['goals'].values()) for c in done)} of {len(done)} cells meet every goal; "
          f"wall {time.perf_counter() - started:.0f} s")  # fmt: skip
    if args.markdown is not None:
        args.markdown.write_text(markdown(done) + "\n")
    if args.json is not None:
        document = {"argv": sys.argv[1:] if argv is None else argv, "options": opts,
                    "cells": done, "all_goals_met": all_met, "complete": True}  # fmt: skip
        args.json.write_text(json.dumps(document, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
