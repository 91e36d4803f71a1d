"""A demo-like database for the dashboard tests: a building, days of the simulated
example house's telemetry, parameter versions, MPC plans and a span of fallback plans."""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
from sqlalchemy.orm import Session

from controller.model.params import STATE_NAMES, ParamBounds
from controller.model.schedule import ComfortSchedule
from controller.sim.closed_loop import Environment
from controller.sim.house import load_house
from controller.sim.simulator import TrueHouse
from controller.sim.thermostat import thermostat_history
from controller.sim.weather import WeatherYear
from controller.units import HOUR_S
from service.db.session import now_ts
from service.repo.buildings import create_building
from service.repo.params import add_param_version
from service.repo.plans import PlanStep, save_plan
from service.repo.telemetry import add_samples

DAY_S = 86400


ZONE = "America/New_York"


FALLBACK_REASON = "MPC failed: the solver did not converge (seeded for the test)"


@dataclass(frozen=True)
class Seeded:
    building_id: str
    first_ts: int
    last_ts: int
    gap_hour_ts: int  # an hour left without samples (missing)
    fallback_hours: tuple[int, ...]  # hour starts with a stored fallback plan
    mpc_hours: tuple[int, ...]
    versions: int


def _synthetic_weather(seed: int = 0) -> WeatherYear:
    """A year of plausible winter weather: a daily cycle, a slow random walk, clear-sky sun."""
    hours = np.arange(8760)
    rng = np.random.default_rng(seed)
    hod = hours % 24
    t_out = (
        3.0 + 5.0 * np.sin(2 * np.pi * (hod - 9) / 24) + 0.2 * np.cumsum(rng.normal(0, 0.3, 8760))
    )
    ghi = np.where((hod >= 7) & (hod <= 17), 650.0 * np.sin(np.pi * (hod - 7) / 10), 0.0)
    return WeatherYear("synthetic", t_out, np.clip(ghi, 0.0, None), 0.0)


def seed_demo_like(
    session: Session, *, now: int | None = None, building_id: str = "demo", days: int = 4
) -> Seeded:
    """Fill ``session``'s database like the demo building; see the module docstring."""
    now = now_ts() if now is None else now
    zone = ZoneInfo(ZONE)
    # Start at a local midnight, so the simulated thermostat's schedule (by clock hour of
    # the simulation) lines up with the building's local comfort schedule.
    local_now = datetime.fromtimestamp(now, UTC).astimezone(zone)
    midnight = (local_now - timedelta(days=days)).replace(hour=0, minute=0, second=0)
    first = int(midnight.timestamp())
    last = (now - 120) // 300 * 300
    n_steps = (last - first) // 300 + 1
    house = load_house()
    truth = TrueHouse.from_houses([house])
    env = Environment(_synthetic_weather(), ComfortSchedule.day_night())
    tel = thermostat_history(truth, env, start_day=10, days=n_steps / 288)
    create_building(
        session,
        building_id=building_id,
        name="Demo house",
        timezone=ZONE,
        p_hp_max_kw=house.p_hp_max_kw,
        p_bh_max_kw=house.p_bh_max_kw,
        created_ts=first - HOUR_S,
    )
    gap = first + 30 * HOUR_S
    samples = [
        (
            first + 300 * k,
            float(tel.t_in_c[0, k]),
            float(tel.t_out_c[0, k]),
            float(tel.q_sol_wm2[0, k]),
            float(tel.p_hp_kw[0, k]),
            float(tel.p_bh_kw[0, k]),
            False,
        )
        for k in range(n_steps)
        if not gap <= first + 300 * k < gap + HOUR_S
    ]
    add_samples(session, building_id=building_id, samples=samples, received_ts=now)

    theta = dict(house.theta_state)
    ranges = ParamBounds().ranges
    for i, (dc, at) in enumerate(
        [(1.3, first + DAY_S), (1.1, first + 2 * DAY_S), (1.0, now - 600)]
    ):
        state = {**theta, "C": theta["C"] * dc, "R_out": theta["R_out"] / dc}
        ident: dict[str, Any] = {
            n: {"value": state[n], "rel_se": 0.05 + 0.02 * i, "identified": True, "at_bound": False}
            for n in STATE_NAMES
        }
        ident["eta"] = {
            "value": state["eta"],
            "rel_se": None,
            "identified": False,
            "at_bound": state["eta"] >= ranges["eta"][1],
        }
        ident["summary"] = "All but eta are identified; the backup heater barely ran."
        cost = None if i == 0 else {"O": 1.0 + i, "R1": 0.05 * i, "R2": 0.5}
        add_param_version(
            session,
            building_id=building_id,
            theta_state=state,
            theta_cost=cost,
            identifiability=ident,
            reason=f"seeded version {i + 1}",
            created_ts=at,
        )

    hour_now = now // HOUR_S * HOUR_S
    fallback = tuple(hour_now - k * HOUR_S for k in (6, 5, 4))
    mpc = tuple(
        h for h in range(hour_now - 20 * HOUR_S, hour_now + HOUR_S, HOUR_S) if h not in fallback
    )
    schedule = ComfortSchedule.day_night()
    for hour in (*mpc, *fallback):
        steps = []
        for j in range(24):
            ts = hour + j * HOUR_S
            local_h = datetime.fromtimestamp(ts, UTC).astimezone(zone).hour
            target = schedule.hourly_c[local_h]
            steps.append(
                PlanStep(
                    ts=ts,
                    p_hp_kw=1.2 + 0.5 * math.sin(j / 4),
                    p_bh_kw=0.3 * (j == 5),
                    t_in_c=target + 0.2,
                )
            )
        source = "fallback" if hour in fallback else "mpc"
        save_plan(
            session,
            building_id=building_id,
            hour_ts=hour,
            source=source,
            setpoint_c=steps[0].t_in_c,
            p_hp_kw=None if source == "fallback" else steps[0].p_hp_kw,
            p_bh_kw=None if source == "fallback" else steps[0].p_bh_kw,
            steps=[] if source == "fallback" else steps,
            reason=FALLBACK_REASON if source == "fallback" else "mpc plan (seeded)",
            generated_ts=hour + 60,
            param_version=3,
        )
    session.commit()
    return Seeded(building_id, first, last, gap, fallback, mpc, 3)
