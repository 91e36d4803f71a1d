"""The hourly control cycle in closed loop through the API, against the thermostat and the
oracle on the same days.

A simulated house (default: the shipped example house, Greensboro TMY3) behind the
virtual gateway posts ``--history-days`` of thermostat-controlled telemetry, then runs
``--days`` in closed loop: every hour ``POST /v1/buildings/{id}/cycle`` (in-process ASGI,
manual clock, fresh SQLite database), and the house applies ``/action``. At the start of
the closed loop the house is forked twice: the thermostat carries on with one copy, the
oracle (true model, perfect forecast, hourly LP) controls the other, so all three start
from the same true state and see the same weather.

    .venv/bin/python bench/closed_loop.py [--history-days 14] [--days 14] [--start-day 11]
        [--gateway power|setpoint] [--field [--field-seed N]]

``--gateway setpoint`` is a setpoint-only gateway (its thermostat follows ``setpoint_c``);
``--field`` turns on the field conditions of :mod:`controller.sim.field` (forecast errors,
sensor noise and rounding, lost samples, one 4-hour gateway outage a week), for the
closed loop and the thermostat's history alike; the oracle keeps perfect information.

Prints cost, discomfort, energy and peak for each controller (Eq. 7 prices w_e 0.15 $/kWh,
w_c 0.2 $/°C·h, w_d 0.8 $/kW per daily peak), the fallback share, the cycle times, and the
goals: cost ≥ 20 % below the thermostat's, within 15 % of the oracle's, fallback share
< 2 % after the initial fit. ``--json PATH`` also writes every figure.
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from controller.kpis import CostWeights, Kpis
from controller.sim.field import GATEWAY_MODES, FieldConditions
from controller.sim.house import load_house
from controller.sim.oracle import OracleController
from controller.sim.weather import load_weather
from service.api.app import create_app
from service.core.clock import ManualClock
from service.core.settings import RateLimitSettings, Settings
from service.db.migrate import upgrade_url
from service.demo.counterfactual import Twin
from service.demo.gateway_loop import VirtualGateway
from service.demo.house import HOUR_S, SimulatedHouse, day_start_ts
from service.demo.replay import CycleRecord, run_hourly_loop
from service.demo.setup import create_demo_building, create_demo_keys, post_thermostat_history
from service.demo.transport import in_process_client

BUILDING = "bench"
WEIGHTS = CostWeights(w_e=0.15, w_c=0.2, w_d=0.8)
COLUMNS = (
    ("cost_usd", "cost $", "{:.2f}"),
    ("energy_cost_usd", "energy $", "{:.2f}"),
    ("discomfort_cost_usd", "discomfort $", "{:.2f}"),
    ("peak_cost_usd", "peak $", "{:.2f}"),
    ("discomfort_degch", "discomfort °C·h", "{:.1f}"),
    ("energy_kwh", "energy kWh", "{:.1f}"),
    ("backup_kwh", "backup kWh", "{:.1f}"),
    ("peak_kw", "peak kW", "{:.2f}"),
    ("daily_peak_sum_kw", "Σ daily peaks kW", "{:.1f}"),
)


def _table(rows: dict[str, Kpis]) -> str:
    width = max(len(c[1]) for c in COLUMNS) + 2
    names = list(rows)
    lines = [" " * width + "".join(f"{n:>12}" for n in names)]
    for key, label, fmt in COLUMNS:
        cells = "".join(f"{fmt.format(getattr(rows[n], key)):>12}" for n in names)
        lines.append(f"{label:<{width}}{cells}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--history-days", type=int, default=14)
    parser.add_argument("--days", type=int, default=14, help="Days in closed loop.")
    parser.add_argument("--start-day", type=int, default=11, help="First closed-loop day.")
    parser.add_argument("--house", type=Path, default=None, help="House file (default: example).")
    parser.add_argument("--weather", default="greensboro")
    parser.add_argument(
        "--calibration-mode", choices=("online", "initial"), default="online",
        help="The building's θ_cost calibration (online: the API's default).",
    )  # fmt: skip
    parser.add_argument("--json", type=Path, default=None, help="Also write the figures here.")
    parser.add_argument("--gateway", choices=GATEWAY_MODES, default="power")
    parser.add_argument("--field", action="store_true", help="Field conditions on.")
    parser.add_argument("--field-seed", type=int, default=0)
    args = parser.parse_args(argv)

    house_file, weather = load_house(args.house), load_weather(args.weather)
    loop_start = day_start_ts(weather, args.start_day)
    loop_end = loop_start + args.days * 24 * HOUR_S
    field = (
        FieldConditions.on(args.field_seed, args.gateway)
        if args.field
        else FieldConditions(gateway=args.gateway)
    )
    house = SimulatedHouse(
        house_file, weather, loop_start - args.history_days * 24 * HOUR_S, field=field
    )

    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        upgrade_url(url)
        settings = Settings(
            database_url=url, rate_limit=RateLimitSettings(rps=0)
        )  # a simulated year, fast
        clock = ManualClock(loop_start)
        app = create_app(settings, clock=clock)
        factory = app.state.sessionmaker
        create_demo_building(
            factory, house_file, building_id=BUILDING, calibration_mode=args.calibration_mode
        )
        keys = create_demo_keys(factory, BUILDING)
        with in_process_client(app) as client:
            gateway = VirtualGateway(
                client, house, key=keys.gateway, building_id=BUILDING, post_every_steps=12,
                field=field,
            )  # fmt: skip
            thermostat = post_thermostat_history(gateway, loop_start)
            loop_step = house.record.n_steps
            therm = Twin(house.fork(), copy.deepcopy(thermostat))
            oracle_house = house.fork()
            oracle = Twin(
                oracle_house, OracleController(oracle_house.truth, oracle_house.env, WEIGHTS)
            )

            def progress(record: CycleRecord) -> None:
                done = (record.hour_ts - loop_start) // HOUR_S + 1
                if done == 1 or done % 24 == 0:
                    print(
                        f"  hour {done:4d}/{args.days * 24}: {record.source:8s} "
                        f"{record.wall_s:6.2f} s  {record.reason[:70]}",
                        file=sys.stderr,
                    )

            started = time.perf_counter()
            records = run_hourly_loop(
                gateway, clock, building_id=BUILDING, operator_key=keys.operator,
                until_ts=loop_end, on_hour=progress,
            )  # fmt: skip
            loop_wall = time.perf_counter() - started
        app.state.engine.dispose()
    t0 = time.perf_counter()
    therm.run_until(loop_end)
    oracle.run_until(loop_end)
    twins_wall = time.perf_counter() - t0

    kpis = {
        "closed loop": house.kpis(WEIGHTS, start=loop_step),
        "thermostat": therm.kpis(WEIGHTS),
        "oracle": oracle.kpis(WEIGHTS),
    }
    ours, base, best = (kpis[k].cost_usd for k in ("closed loop", "thermostat", "oracle"))
    first_mpc = next((i for i, r in enumerate(records) if r.source == "mpc"), len(records))
    cut = {h for h, s in gateway.stats.hour_source.items() if s == "outage"}
    after_fit = [r for r in records[first_mpc:] if r.hour_ts not in cut]  # outside outages
    fallback_share = sum(r.source == "fallback" for r in after_fit) / max(len(after_fit), 1)
    cycle_s = [r.wall_s for r in records]
    later_s = [r.wall_s for r in records[1:]] or cycle_s
    steps = gateway.stats.steps
    figures: dict[str, Any] = {
        "house": house_file.name,
        "weather": weather.name,
        "history_days": args.history_days,
        "closed_loop_days": args.days,
        "start_day": args.start_day,
        "calibration_mode": args.calibration_mode,
        "field": field.describe(),
        "outage_hours": len(cut),
        "weights": WEIGHTS.to_dict(),
        "kpis": {name: k.to_dict() for name, k in kpis.items()},
        "cost_vs_thermostat": ours / base - 1.0,
        "cost_vs_oracle": ours / best - 1.0,
        "hours": len(records),
        "hours_before_first_mpc": first_mpc,
        "fallback_share_after_initial_fit": fallback_share,
        "fallback_hours_total": sum(r.source == "fallback" for r in records),
        "gateway_steps": dict(steps),
        "first_cycle_s": cycle_s[0] if cycle_s else None,
        "median_cycle_s": statistics.median(later_s) if later_s else None,
        "p95_cycle_s": sorted(later_s)[int(0.95 * (len(later_s) - 1))] if later_s else None,
        "median_phases_s": {
            p: statistics.median(r.phases_s.get(p, 0.0) for r in records[1:])
            for p in sorted({p for r in records[1:] for p in r.phases_s})
        },
        "closed_loop_wall_s": loop_wall,
        "counterfactuals_wall_s": twins_wall,
        "fallback_reasons": sorted({r.reason for r in records if r.source == "fallback"}),
    }

    print(
        f"closed loop through the API: {house_file.name} house, {weather.name}, "
        f"{args.history_days} days of thermostat history, then {args.days} days from day "
        f"{args.start_day} ({args.calibration_mode} calibration)"
    )
    print(_table(kpis))
    print(
        f"cost vs thermostat {100 * figures['cost_vs_thermostat']:+.1f} % (goal ≤ −20 %), "
        f"vs oracle {100 * figures['cost_vs_oracle']:+.1f} % (goal ≤ +15 %)"
    )
    print(
        f"fallback share after the initial fit {100 * fallback_share:.2f} % of "
        f"{len(after_fit)} h (goal < 2 %); hours before the first MPC plan: {first_mpc}; "
        f"gateway steps {dict(steps)}"
    )
    phases = figures["median_phases_s"]
    print(
        f"cycle time: first (initial fit) {figures['first_cycle_s']:.2f} s, median of the "
        f"others {figures['median_cycle_s']:.3f} s, p95 {figures['p95_cycle_s']:.3f} s; "
        f"median phases {json.dumps({k: round(v, 4) for k, v in phases.items()})}"
    )
    if figures["fallback_reasons"]:
        print("fallback reasons: " + "; ".join(figures["fallback_reasons"][:5]))
    goals = {
        "cost ≥ 20 % below the thermostat": figures["cost_vs_thermostat"] <= -0.20,
        "cost within 15 % of the oracle": figures["cost_vs_oracle"] <= 0.15,
        "fallback share < 2 % after the initial fit": fallback_share < 0.02,
    }
    figures["goals"] = goals
    for goal, met in goals.items():
        print(f"  {'met   ' if met else 'MISSED'} {goal}")
    if args.json is not None:
        args.json.write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
