"""Fault scenarios through the hourly cycle: a 2R1C house with known parameters
(``TRUE``) simulated at 5-minute resolution, its telemetry with faults, and a runner that
starts from a first fit and runs the cycle hour by hour."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from controller.learning import HourlyData, RewardWeights, initial_cost_guess, state_loss
from controller.learning.synthetic import random_actions, random_weather
from controller.model.params import ParamBounds, ThermalParams
from controller.model.thermal import simulate_hours
from controller.units import HOUR_S
from service.core.settings import Settings
from service.cycle.planning.config import agent_config
from service.cycle.scheduling.runner import CycleOutcome, run_cycle
from service.db.engine import make_engine
from service.db.models import Building, ParamVersion
from service.db.session import make_sessionmaker
from service.repo.buildings import create_building
from service.repo.forecasts import store_forecast
from service.repo.params import add_param_version
from service.repo.telemetry import Sample, add_samples

T0 = 1_700_000_000 // 86_400 * 86_400  # a UTC midnight


N = 320  # simulated hours


F0 = 150  # the first faulty hour; learned up to F0 - 1


TRUE = ThermalParams.create(C=4.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.95, alpha=3.0)


FIRST_FIT = ThermalParams.create(C=3.5, R_m=1.8, R_out=4.5, T_m=20.0, eta=0.9, alpha=2.5)


WEATHER = random_weather(1, N, seed=5)


U_KW = random_actions(1, N, seed=5, p_hp_max_kw=3.0, p_bh_max_kw=6.0, p_bh_on=0.1)


SETTINGS = Settings()  # the daemon's defaults: 96-hour online window, 24 held out


HOLDOUT_H = agent_config(SETTINGS).online.holdout_h


def simulate(segments: tuple[tuple[int, ThermalParams, float], ...]) -> np.ndarray:
    """True indoor temperature every 5 minutes, (12 N + 1,): consecutive segments of
    (hours, house, fraction of the reported heat that reaches the house)."""
    x = [torch.tensor([[20.0]], dtype=torch.float64)]
    k = 0
    for hours, house, heat in segments:

        def fine(t: torch.Tensor, k: int = k, hours: int = hours) -> torch.Tensor:
            return t[:, k : k + hours].repeat_interleave(12, dim=1)

        u, t_out, q_sol = fine(U_KW) * heat, fine(WEATHER.t_out_c), fine(WEATHER.q_sol_wm2)
        x.append(simulate_hours(house, x[-1][:, -1], u, t_out, q_sol, dt_h=1 / 12))
        k += hours
    assert k == N
    return torch.cat(x, dim=1)[0].numpy()


def samples(x: np.ndarray, *, offline: range = range(0), stuck: range = range(0)) -> list[Sample]:
    """The gateway's 5-minute telemetry of the simulation: nothing while ``offline``, the
    reading of the first ``stuck`` hour's start during ``stuck``."""
    out: list[Sample] = []
    for i in range(12 * N):
        h = i // 12
        if h in offline:
            continue
        t_in = float(x[12 * stuck.start]) if h in stuck else float(x[i])
        out.append((T0 + 300 * i, round(t_in, 3), float(WEATHER.t_out_c[0, h]),
                    float(WEATHER.q_sol_wm2[0, h]), float(U_KW[0, h, 0]), float(U_KW[0, h, 1]),
                    False))  # fmt: skip
    return out


@lru_cache(maxsize=1)
def _truth_data() -> HourlyData:
    x = simulate(((N, TRUE, 1.0),))[::12]
    a, b = F0 - 50, F0 - 2  # fault-free hours of the true house
    return HourlyData.create(
        t_in_c=torch.tensor(x[a:b])[None], t_out_c=WEATHER.t_out_c[:, a:b],
        q_sol_wm2=WEATHER.q_sol_wm2[:, a:b], u_kw=U_KW[:, a:b],
    )  # fmt: skip


def truth_mse(theta: dict[str, float]) -> float:
    """How well θ_state predicts the true house: 24-hour rollout MSE, °C²."""
    return float(state_loss(ThermalParams.from_dicts([theta]), _truth_data(), 24))


@dataclass
class Run:
    factory: sessionmaker[Session]
    outcomes: dict[int, CycleOutcome]

    def versions(self) -> list[ParamVersion]:
        with self.factory() as s:
            stmt = select(ParamVersion).where(ParamVersion.building_id == "b")
            return list(s.scalars(stmt.order_by(ParamVersion.version)))

    def kinds(self, hours: range) -> set[str]:
        """Fallback kinds (or "mpc") of the cycles run in ``hours``."""
        return {
            o.learning.get("fallback_kind", "mpc") if o.source == "fallback" else "mpc"
            for h, o in self.outcomes.items()
            if h in hours
        }


@contextmanager
def scenario_runner(db_url: str) -> Iterator[Callable[[list[Sample], range], Run]]:
    """``run(rows, cycle_hours)``: building ``b`` with ``rows`` of telemetry, a forecast and
    a first fit learned up to hour F0 - 1, then the cycle at each of ``cycle_hours``; every
    published θ_state is checked to lie in the bounds. The engines close on exit."""
    engines = []

    def run(rows: list[Sample], cycle_hours: range) -> Run:
        engine = make_engine(db_url)
        engines.append(engine)
        factory = make_sessionmaker(engine)
        cost = initial_cost_guess(RewardWeights(), torch.tensor([[3.0, 6.0]], dtype=torch.float64))
        with factory() as s:
            create_building(s, building_id="b", name="b", timezone="UTC", p_hp_max_kw=3.0,
                            p_bh_max_kw=6.0)  # fmt: skip
            add_samples(s, building_id="b", samples=rows, received_ts=0)
            store_forecast(
                s, building_id="b", issued_ts=T0,
                hours=[(T0 + h * HOUR_S, float(WEATHER.t_out_c[0, min(h, N - 1)]),
                        float(WEATHER.q_sol_wm2[0, min(h, N - 1)])) for h in range(N + 24)],
            )  # fmt: skip
            v = add_param_version(
                s, building_id="b", theta_state=FIRST_FIT.to_dicts()[0],
                theta_cost=cost.to_dicts()[0], reason="initial-fit",
            )  # fmt: skip
            b = s.get(Building, "b")
            assert b is not None
            v.learned_until_ts = b.learned_until_ts = T0 + (F0 - 1) * HOUR_S
            b.calibration_needed = False
            s.commit()
        outcomes = {
            h: run_cycle(factory, building_id="b", at_ts=T0 + h * HOUR_S, settings=SETTINGS)
            for h in cycle_hours
        }
        out = Run(factory, outcomes)
        bounds = ParamBounds()
        for v in out.versions():  # parameters never leave their bounds
            assert bool(bounds.contains(ThermalParams.from_dicts([v.theta_state]))[0]), (
                v.theta_state
            )
        return out

    try:
        yield run
    finally:
        for engine in engines:
            engine.dispose()
