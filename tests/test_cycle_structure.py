"""The cycle's model structure: chosen at the first fit, stored with the version, shown in
``/params`` with why it was chosen and the estimated mass temperature, planned with."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy.orm import Session, sessionmaker

from controller.sim.closed_loop import Environment
from controller.sim.simulator import TrueHouse
from controller.sim.thermostat import thermostat_history
from controller.sim.weather import load_weather
from controller.units import HOUR_S as H
from service.api.routers.params import model_json
from service.cycle.scheduling.runner import run_cycle, run_due_cycles
from service.db.engine import make_engine
from service.db.migrate import upgrade
from service.db.session import make_sessionmaker
from service.repo.telemetry import Sample
from tests.helpers.cycle import HOUSE, START, fast_settings, new_building, versions


def _factory(tmp_path: Path) -> sessionmaker[Session]:
    engine = make_engine(f"sqlite:///{tmp_path / 'db.sqlite'}")
    upgrade(engine)
    return make_sessionmaker(engine)


# A heavy house: a large mass, closely coupled to the air, that starts 5 °C cold.
HEAVY = replace(
    HOUSE,
    theta_state={**HOUSE.theta_state, "R_m": 0.5, "T_m": 15.0},
    simulator=replace(HOUSE.simulator, C_m=40.0),
)


def _samples(house: object, days: float) -> list[Sample]:
    truth = TrueHouse.from_houses([house])  # type: ignore[list-item]
    env = Environment(load_weather(), HOUSE.schedule)
    tel = thermostat_history(truth, env, 15, days)
    ts = (tel.ts.asi8 // 10**9).astype(np.int64)
    cols = [tel.t_in_c[0], tel.t_out_c[0], tel.q_sol_wm2[0], tel.p_hp_kw[0], tel.p_bh_kw[0]]
    return [(int(t), *(float(c[k]) for c in cols), False) for k, t in enumerate(ts)]  # type: ignore[misc]


@pytest.mark.parametrize(("house", "expected"), [(HOUSE, None), (HEAVY, "two-node")])
def test_first_fit_chooses_a_structure_and_params_say_why(
    tmp_path: Path, house: object, expected: str | None
) -> None:
    # Eight days of thermostat history, the first fit after seven. The example house's
    # mass node (C_m = 20 kWh/°C) may or may not pay off; the heavy house's must.
    factory = _factory(tmp_path)
    new_building(factory, "h1", _samples(house, 8))
    settings = fast_settings("x")
    first = run_cycle(factory, building_id="h1", at_ts=START + 168 * H, settings=settings)
    assert first.source == "mpc", first.reason
    v = versions(factory, "h1")[-1]
    shown = model_json(v)
    held = shown["heldout_mse_c2"]
    assert expected is None or shown["structure"] == expected
    assert set(held) == {"2R1C", "two-node"}
    assert shown["why"].startswith(shown["structure"] + ": held-out 24-hour prediction error")
    if shown["structure"] == "two-node":
        assert v.theta_state["C_m"] == shown["C_m"]["value"]
        assert held["two-node"] < 0.9 * held["2R1C"]
    else:
        assert "C_m" not in v.theta_state and shown["C_m"] is None
    # The next hours learn and plan with that structure, from an estimated state.
    for hour in (169, 170):
        out = run_cycle(factory, building_id="h1", at_ts=START + hour * H, settings=settings)
        assert out.source == "mpc", out.reason
    last = model_json(versions(factory, "h1")[-1])
    assert (last["structure"], last["why"]) == (shown["structure"], shown["why"])
    assert math.isfinite(last["t_mass_c"])
    if last["structure"] == "two-node":
        assert last["t_mass_std_c"] is not None and last["disturbance_kw"] is not None


def test_the_batched_cycle_learns_and_plans_two_node_buildings(tmp_path: Path) -> None:
    factory = _factory(tmp_path)
    new_building(factory, "heavy", _samples(HEAVY, 8))
    new_building(factory, "plain", _samples(HOUSE, 8))
    new_building(factory, "heavy2", _samples(HEAVY, 8))
    settings = fast_settings("x")
    for hour in (168, 169, 170):
        outs = run_due_cycles(factory, at_ts=START + hour * H, settings=settings)
        assert {o.building_id: o.source for o in outs} == {
            "heavy": "mpc", "plain": "mpc", "heavy2": "mpc"
        }, [o.reason for o in outs]  # fmt: skip
        if hour > 168:  # steady hours: the two-node buildings' guard ran, in one batch
            by_id = {o.building_id: o for o in outs}
            for b in ("heavy", "heavy2"):
                assert by_id[b].learning["online_update"]["status"] in ("checked", "re-identified")
    for b in ("heavy", "heavy2"):
        shown = model_json(versions(factory, b)[-1])
        assert shown["structure"] == "two-node"
        assert math.isfinite(shown["t_mass_c"]) and shown["disturbance_kw"] is not None
