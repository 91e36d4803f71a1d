"""Learning under faults, through the hourly cycle (``run_cycle``) on a database.

A 2R1C house with known parameters (``TRUE``) is simulated at 5-minute resolution under
well-exciting random heating and random weather (controller.learning.synthetic); its
first fit is done (an ``initial-fit`` version close to the truth, learned up to hour
``F0 − 1``). From hour ``F0`` one fault is injected, then good data return:

* a stuck indoor sensor (the reading frozen for 12 h);
* hours with zero coverage (the gateway offline for 8 h);
* a heater that does nothing (30 h of reported heat-pump power that heats nothing);
* a sudden house change (a window left open for 8 h: R_out from 5 to 0.8 °C/kW).

The cycle runs every few hours. In every scenario every published θ_state lies inside
the physical bounds, the hour falls back with its reason when it must, and the
controller plans with the MPC again once good data return. How well a model describes
the house is measured against the truth: the 24-hour rollout MSE (°C²) of its θ_state on
48 hours of the true house's fault-free data.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import pytest
import torch
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from controller.learning import HourlyData, RewardWeights, initial_cost_guess, state_loss
from controller.learning.synthetic import random_actions, random_weather
from controller.model.params import ParamBounds, ThermalParams
from controller.model.thermal import simulate_hours
from service.core.settings import Settings
from service.cycle.planning.config import agent_config
from service.cycle.scheduling.runner import CycleOutcome, run_cycle
from service.cycle.storage.readings import stuck_hours
from service.db.engine import make_engine
from service.db.models import Building, ParamVersion
from service.db.session import make_sessionmaker
from service.repo.buildings import create_building
from service.repo.forecasts import store_forecast
from service.repo.params import add_param_version
from service.repo.telemetry import Sample, add_samples, get_hourly

H = 3600
T0 = 1_700_000_000 // 86_400 * 86_400  # a UTC midnight
N = 320  # simulated hours
F0 = 150  # the first faulty hour; learned up to F0 - 1
TRUE = ThermalParams.create(C=4.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=0.95, alpha=3.0)
FIRST_FIT = ThermalParams.create(C=3.5, R_m=1.8, R_out=4.5, T_m=20.0, eta=0.9, alpha=2.5)
OPEN_WINDOW = ThermalParams.create(C=4.0, R_m=1.5, R_out=0.8, T_m=20.0, eta=0.95, alpha=3.0)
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


@pytest.fixture
def run_scenario(db_url: str) -> Any:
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
                hours=[(T0 + h * H, float(WEATHER.t_out_c[0, min(h, N - 1)]),
                        float(WEATHER.q_sol_wm2[0, min(h, N - 1)])) for h in range(N + 24)],
            )  # fmt: skip
            v = add_param_version(
                s, building_id="b", theta_state=FIRST_FIT.to_dicts()[0],
                theta_cost=cost.to_dicts()[0], reason="initial-fit",
            )  # fmt: skip
            b = s.get(Building, "b")
            assert b is not None
            v.learned_until_ts = b.learned_until_ts = T0 + (F0 - 1) * H
            b.calibration_needed = False
            s.commit()
        outcomes = {
            h: run_cycle(factory, building_id="b", at_ts=T0 + h * H, settings=SETTINGS)
            for h in cycle_hours
        }
        out = Run(factory, outcomes)
        bounds = ParamBounds()
        for v in out.versions():  # parameters never leave their bounds
            assert bool(bounds.contains(ThermalParams.from_dicts([v.theta_state]))[0]), (
                v.theta_state
            )
        return out

    yield run
    for engine in engines:
        engine.dispose()


def test_stuck_indoor_sensor(run_scenario: Any) -> None:
    stuck = range(F0, F0 + 12)
    run = run_scenario(samples(simulate(((N, TRUE, 1.0),)), stuck=stuck), range(F0 + 1, F0 + 40, 2))
    # Once the reading has been frozen for six hours, the hour falls back, saying why.
    frozen = {h: o for h, o in run.outcomes.items() if stuck.start + 6 < h <= stuck.stop}
    assert frozen and all(o.source == "fallback" and "stuck" in o.reason for o in frozen.values())
    # The frozen hours are never learned from (nor judged by): masked in the history.
    with run.factory() as s:
        history = get_hourly(s, building_id="b", start_ts=T0, end_ts=T0 + N * H)
    assert np.flatnonzero(stuck_hours(history)).tolist() == list(stuck)
    # So nothing that learned around them poisons the guard: once the reading has moved
    # for two hours (the jump rule), every hour plans with the MPC again.
    assert run.kinds(range(stuck.stop + 3, N)) == {"mpc"}
    assert "learning-rejected" not in run.kinds(range(N))
    assert max(truth_mse(v.theta_state) for v in run.versions()) < 0.1


def test_hours_with_zero_coverage(run_scenario: Any) -> None:
    offline = range(F0, F0 + 8)
    x = simulate(((N, TRUE, 1.0),))
    run = run_scenario(samples(x, offline=offline), range(F0 + 1, F0 + 30, 2))
    during = [o for h, o in run.outcomes.items() if offline.start < h <= offline.stop]
    assert during and all("no fresh indoor temperature" in o.reason for o in during)
    assert run.kinds(range(offline.stop + 1, N)) == {"mpc"}  # the first hour with data plans
    with run.factory() as s:
        history = get_hourly(s, building_id="b", start_ts=T0, end_ts=T0 + N * H)
        b = s.get(Building, "b")
        assert b is not None and b.learned_until_ts is not None
    # The watermark went past the gap; its hours are missing, so no loss ever saw them.
    assert b.learned_until_ts >= T0 + offline.stop * H
    assert history.missing[offline.start : offline.stop].all()
    assert max(truth_mse(v.theta_state) for v in run.versions()) < 0.1


def test_heater_that_does_nothing(run_scenario: Any) -> None:
    dead = range(F0, F0 + 30)
    x = simulate(((F0, TRUE, 1.0), (len(dead), TRUE, 0.0), (N - dead.stop, TRUE, 1.0)))
    run = run_scenario(samples(x), range(F0 + 1, N - 1, 3))
    # The model in use stops describing the house: learning is refused and the hour
    # falls back, saying so.
    refused = [
        o for o in run.outcomes.values() if o.learning.get("fallback_kind") == "learning-rejected"
    ]
    assert refused and all("learning rejected" in o.reason for o in refused)
    # A fault lasting longer than the held-out day looks like a lasting change, so the
    # model may follow it (within the bounds); once the online window holds only good
    # hours again, learning recovers: the MPC plans and the model describes the house.
    recovered = dead.stop + SETTINGS.cycle.online_window_h + 24
    assert run.kinds(range(recovered, N)) == {"mpc"}
    assert truth_mse(run.versions()[-1].theta_state) < 0.1


def test_window_left_open(run_scenario: Any) -> None:
    opened = range(F0, F0 + 8)
    x = simulate(((F0, TRUE, 1.0), (len(opened), OPEN_WINDOW, 1.0), (N - opened.stop, TRUE, 1.0)))
    run = run_scenario(samples(x), range(F0 + 1, F0 + 80, 3))
    before = truth_mse(run.versions()[0].theta_state)
    # While the house behaves unlike its model, learning is refused and the hour falls back.
    assert "learning-rejected" in run.kinds(range(opened.start, opened.stop + 12))
    # The guard refuses the updates the open window would bend: no version describes
    # the true house much worse than the first fit did.
    worst = max(truth_mse(v.theta_state) for v in run.versions())
    assert worst < max(3 * before, 0.1), (before, worst)
    # Once the held-out day no longer holds the open window, the MPC plans again.
    assert run.kinds(range(opened.stop + HOLDOUT_H + 12, N)) == {"mpc"}
