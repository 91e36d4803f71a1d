"""The hourly cycle on a database: the simulated example house's telemetry under the
thermostat, settings with small learning budgets, buildings and their rows, a fitted database."""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from controller.sim.closed_loop import Environment
from controller.sim.house import load_house
from controller.sim.simulator import TrueHouse
from controller.sim.thermostat import thermostat_history
from controller.sim.weather import load_weather
from controller.units import HOUR_S
from service.core.settings import CycleSettings, Settings
from service.cycle.scheduling.runner import run_cycle
from service.db.engine import make_engine
from service.db.models import Building, CycleRun, ParamVersion, Plan
from service.db.session import make_sessionmaker
from service.repo.buildings import create_building
from service.repo.telemetry import Sample, add_samples

TZ = "Etc/GMT+5"  # the weather file's fixed UTC-5, so local hours match the simulation


HOUSE = load_house()


# Small iteration counts keep a first fit to about a second; the defaults are larger.
FAST: dict[str, Any] = {
    "sysid_iter": 10,
    "sysid_starts": 2,
    "imitation_epochs": 5,
    "calibration_iter": 20,
    "calibration_windows": 4,
}


@lru_cache(maxsize=4)
def thermostat_samples(days: float, start_day: int = 15) -> tuple[Sample, ...]:
    """5-minute telemetry of the example house under the thermostat, from 00:00 local."""
    truth = TrueHouse.from_houses([HOUSE])
    env = Environment(load_weather(), HOUSE.schedule)
    tel = thermostat_history(truth, env, start_day, days)
    ts = (tel.ts.asi8 // 10**9).astype(np.int64)
    cols = [tel.t_in_c[0], tel.t_out_c[0], tel.q_sol_wm2[0], tel.p_hp_kw[0], tel.p_bh_kw[0]]
    return tuple(
        (int(t), *(float(c[k]) for c in cols), False)  # type: ignore[misc]
        for k, t in enumerate(ts)
    )


def fast_settings(url: str, **overrides: Any) -> Settings:
    """The daemon's settings on ``url`` with small learning budgets; ``overrides`` are
    fields of :class:`~service.core.settings.CycleSettings`."""
    return Settings(database_url=url, cycle=CycleSettings(**{**FAST, **overrides}))


def new_building(
    factory: sessionmaker[Session],
    building_id: str,
    samples: Sequence[Sample] = (),
    **options: Any,
) -> None:
    """A building with the example house's limits and schedule, and its telemetry."""
    with factory() as s:
        create_building(
            s, building_id=building_id, name=building_id, timezone=TZ, p_hp_max_kw=3.0,
            p_bh_max_kw=6.0, comfort_schedule_c=list(HOUSE.schedule.hourly_c), **options,
        )  # fmt: skip
        if samples:
            add_samples(s, building_id=building_id, samples=list(samples), received_ts=0)
        s.commit()


def versions(factory: sessionmaker[Session], building_id: str) -> list[ParamVersion]:
    with factory() as s:
        stmt = select(ParamVersion).where(ParamVersion.building_id == building_id)
        return list(s.scalars(stmt.order_by(ParamVersion.version)))


def building_row(factory: sessionmaker[Session], building_id: str) -> Building:
    with factory() as s:
        b = s.get(Building, building_id)
        assert b is not None
        return b


def plan_row(factory: sessionmaker[Session], building_id: str, hour: int) -> Plan:
    with factory() as s:
        p = s.get(Plan, (building_id, hour))
        assert p is not None
        return p


START = thermostat_samples(5)[0][0]  # 00:00 local of the first day


FIT_H = START + 96 * HOUR_S  # the first cycle: four days of history


def fitted_database(folder: Path) -> Path:
    """A SQLite database in ``folder`` whose building ``h1`` (online mode) had its first
    fit at FIT_H, with a fifth day of telemetry after it (the ``fitted_template``
    fixture; tests work on copies)."""
    from service.db.migrate import upgrade

    path = folder / "fitted.db"
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    factory = make_sessionmaker(engine)
    new_building(factory, "h1", thermostat_samples(5))
    out = run_cycle(factory, building_id="h1", at_ts=FIT_H, settings=fast_settings("x"))
    assert out.source == "mpc", out.reason
    engine.dispose()
    return path


def runs(factory: sessionmaker[Session]) -> list[tuple[str, int]]:
    with factory() as s:
        rows = [
            (str(b), int(h)) for b, h in s.execute(select(CycleRun.building_id, CycleRun.hour_ts))
        ]
        return sorted(rows, key=lambda r: (r[1], r[0]))
