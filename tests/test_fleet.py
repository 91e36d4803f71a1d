"""The batched fleet cycle: the same plans as one building at a time, isolation of a
building with bad data or a failing solve, chunking, and the stacking helpers.

Buildings are clones of one fitted house (same telemetry and version), each with its own
indoor readings for the planned hour, so that their problems differ.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from sqlalchemy import Engine, select, text, update
from sqlalchemy.orm import Session, sessionmaker

import service.cycle.planning.batch as batch_compute
from controller.agent import hourly as agent
from controller.model.params import ThermalParams
from controller.units import HOUR_S
from service.cycle.planning.stacking import stack, take
from service.cycle.scheduling.fleet_hour import run_batch
from service.cycle.scheduling.runner import run_cycle, run_due_cycles
from service.db.engine import make_engine
from service.db.models import CycleRun, Plan, Telemetry
from service.db.session import make_sessionmaker
from tests.helpers.cycle import FIT_H, fast_settings, new_building, thermostat_samples
from tests.helpers.database import clone_building

CLONES = ("h2", "h3", "h4")


@pytest.fixture
def fleet(db_url: str) -> Iterator[tuple[Engine, sessionmaker[Session], str]]:
    """Four fitted buildings (first fit at FIT_H); the indoor readings of the hour before
    FIT_H + H shifted per building so that each has its own start state."""
    engine = make_engine(db_url)
    factory = make_sessionmaker(engine)
    new_building(factory, "h1", thermostat_samples(5))
    first = run_cycle(factory, building_id="h1", at_ts=FIT_H, settings=fast_settings(db_url))
    assert first.source == "mpc", first.reason
    for k, b in enumerate(CLONES, start=1):
        clone_building(engine, "h1", b)
        with engine.begin() as conn:
            conn.execute(
                update(Telemetry)
                .where(Telemetry.building_id == b, Telemetry.ts >= FIT_H + HOUR_S - 900)
                .values(t_in_c=Telemetry.t_in_c + 0.4 * k)
            )
    yield engine, factory, db_url
    engine.dispose()


def _plans(factory: sessionmaker[Session], hour: int) -> dict[str, Plan]:
    with factory() as s:
        return {p.building_id: p for p in s.scalars(select(Plan).where(Plan.hour_ts == hour))}


def _u(plan: Plan) -> np.ndarray:
    return np.array([[s["p_hp_kw"], s["p_bh_kw"]] for s in plan.steps], dtype=float)


def test_a_batch_plans_as_each_building_alone(
    fleet: tuple[Engine, sessionmaker[Session], str],
) -> None:
    engine, factory, url = fleet
    settings = fast_settings(url)
    hour = FIT_H + HOUR_S
    alone = {
        b: run_cycle(factory, building_id=b, at_ts=hour, settings=settings) for b in ("h1", "h3")
    }
    singles = _plans(factory, hour)
    # Run the hour again for all four in one batch: learning does not repeat (watermark),
    # so the batch must reproduce the plans of the buildings planned alone.
    with engine.begin() as conn:
        conn.execute(text("DELETE FROM cycle_runs WHERE hour_ts = :h"), {"h": hour})
    report = run_batch(
        factory, building_ids=["h1", "h2", "h3", "h4"], at_ts=hour, settings=settings
    )
    assert not report.skipped and report.chunks == 1
    assert [o.building_id for o in report.outcomes] == ["h1", "h2", "h3", "h4"]
    assert all(o.source == "mpc" for o in report.outcomes), [o.reason for o in report.outcomes]
    batched = _plans(factory, hour)
    for b in ("h1", "h3"):
        assert_allclose(_u(batched[b]), _u(singles[b]), atol=2e-3)
        assert batched[b].setpoint_c == pytest.approx(singles[b].setpoint_c, abs=2e-3)
        assert report.outcomes[0].param_version is not None
    assert alone["h1"].learning.get("online_update", {}).get("status") in {
        "accepted", "rejected", "skipped",
    }  # fmt: skip
    # Different start states: different first-hour temperatures.
    assert len({round(batched[b].setpoint_c, 3) for b in batched}) == 4
    assert set(report.phases_s) >= {"resample", "load", "learn", "calibrate", "solve", "write"}
    assert report.phases_s["solve"] > 0 and report.phases_s["learn"] > 0


def test_bad_data_and_failed_solves_cost_only_their_building(
    fleet: tuple[Engine, sessionmaker[Session], str], monkeypatch: pytest.MonkeyPatch
) -> None:
    engine, factory, url = fleet
    hour = FIT_H + HOUR_S
    with engine.begin() as conn:  # h2: no indoor reading in the last 15 minutes
        conn.execute(
            text("DELETE FROM telemetry WHERE building_id = 'h2' AND ts >= :t"), {"t": hour - 3000}
        )
    with factory() as s:  # h4's start state is recognisable in the stacked problem
        x0 = s.scalars(
            select(Telemetry.t_in_c)
            .where(Telemetry.building_id == "h4", Telemetry.ts < hour)
            .order_by(Telemetry.ts.desc())
            .limit(1)
        ).one()
    real_plan = agent.plan
    calls: list[int] = []

    def plan(model: Any, problem: Any, *args: Any, **kwargs: Any) -> Any:
        calls.append(int(problem.x0_c.shape[0]))
        if bool((problem.x0_c - x0).abs().lt(1e-9).any()):
            raise agent.AgentError("the MPC failed: injected")
        return real_plan(model, problem, *args, **kwargs)

    monkeypatch.setattr(batch_compute.agent, "plan", plan)
    out = {
        o.building_id: o for o in run_due_cycles(factory, at_ts=hour, settings=fast_settings(url))
    }
    assert set(out) == {"h1", "h2", "h3", "h4"}
    assert out["h1"].source == out["h3"].source == "mpc"
    assert out["h2"].source == "fallback" and "no fresh indoor temperature" in out["h2"].reason
    assert out["h4"].source == "fallback" and out["h4"].learning["fallback_kind"] == "solver-failed"
    assert calls[0] == 3 and len(calls) > 1  # one batch of three, then bisected
    with factory() as s:
        runs = s.scalars(select(CycleRun.building_id).where(CycleRun.hour_ts == hour)).all()
    assert sorted(runs) == ["h1", "h2", "h3", "h4"]


def test_chunks_and_unknown_buildings(fleet: tuple[Engine, sessionmaker[Session], str]) -> None:
    _, factory, url = fleet
    settings = fast_settings(url, batch_size=3)
    report = run_batch(
        factory,
        building_ids=["h1", "h2", "nope", "h3", "h4"],
        at_ts=FIT_H + HOUR_S,
        settings=settings,
    )
    assert report.chunks == 2 and set(report.skipped) == {"nope"}
    assert sorted(o.building_id for o in report.outcomes) == ["h1", "h2", "h3", "h4"]
    assert sum(o.total_s for o in report.outcomes) == pytest.approx(report.total_s, rel=1e-6)


def test_stack_and_take_round_trip() -> None:
    a = ThermalParams.create(C=3.0, R_m=1.5, R_out=4.0, T_m=20.0, eta=0.99, alpha=3.0)
    b = ThermalParams.create(C=[5.0, 6.0], R_m=1.0, R_out=2.0, T_m=19.0, eta=0.9, alpha=1.0)
    both = stack([a, b])
    assert both.batch_size == 3
    assert_allclose(take(both, [1, 2]).stack().numpy(), b.stack().numpy())
    t = torch.zeros(1, 24, dtype=torch.float64)
    p = agent.hour_problem(torch.tensor([20.0]), t, t, t + 21.0, torch.tensor([[3.0, 6.0]]))
    three = stack([p, p, p])
    assert three.building.tolist() == [0, 1, 2] and three.x0_c.shape == (3,)
    assert take(three, [2]).building.tolist() == [0]
