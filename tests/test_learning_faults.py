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

from typing import Any

import numpy as np

from controller.model.params import ThermalParams
from controller.units import HOUR_S
from service.cycle.storage.readings import stuck_hours
from service.db.models import Building
from service.repo.telemetry import get_hourly
from tests.helpers.faults import (
    F0,
    HOLDOUT_H,
    SETTINGS,
    T0,
    TRUE,
    N,
    samples,
    simulate,
    truth_mse,
)

OPEN_WINDOW = ThermalParams.create(C=4.0, R_m=1.5, R_out=0.8, T_m=20.0, eta=0.95, alpha=3.0)


def test_stuck_indoor_sensor(run_scenario: Any) -> None:
    stuck = range(F0, F0 + 12)
    run = run_scenario(samples(simulate(((N, TRUE, 1.0),)), stuck=stuck), range(F0 + 1, F0 + 40, 2))
    # Once the reading has been frozen for six hours, the hour falls back, saying why.
    frozen = {h: o for h, o in run.outcomes.items() if stuck.start + 6 < h <= stuck.stop}
    assert frozen and all(o.source == "fallback" and "stuck" in o.reason for o in frozen.values())
    # The frozen hours are never learned from (nor judged by): masked in the history.
    with run.factory() as s:
        history = get_hourly(s, building_id="b", start_ts=T0, end_ts=T0 + N * HOUR_S)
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
        history = get_hourly(s, building_id="b", start_ts=T0, end_ts=T0 + N * HOUR_S)
        b = s.get(Building, "b")
        assert b is not None and b.learned_until_ts is not None
    # The watermark went past the gap; its hours are missing, so no loss ever saw them.
    assert b.learned_until_ts >= T0 + offline.stop * HOUR_S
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
