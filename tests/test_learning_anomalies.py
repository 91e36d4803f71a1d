"""COP anomalies (controller.learning.anomalies): heat-pump hours whose heat never arrived
are found by the robust innovation rule and kept out of learning (the first fit's warm
start and the hourly update with its guard); clean data, synthetic or the simulator's
mismatched house under a thermostat, flag nothing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from controller.agent import hourly as agent
from controller.agent.fit import warm_start
from controller.learning import HourlyData, LearningError, state_loss
from controller.learning.anomalies import anomalous_hours, exclude_hours
from controller.learning.synthetic import random_actions, random_weather, simulate_data
from controller.model.params import ThermalParams
from controller.sim.closed_loop import Environment
from controller.sim.house import load_house
from controller.sim.learned import hourly_series
from controller.sim.simulator import SIM_DT_H, TrueHouse
from controller.sim.thermostat import thermostat_history
from controller.sim.weather import load_weather

TRUE = ThermalParams.create(
    C=[8.0, 4.0], R_m=[1.5, 3.0], R_out=[5.0, 8.0], T_m=[20.0, 18.0], eta=[0.95, 0.9],
    alpha=[3.0, 1.5],
)  # fmt: skip
OFF = agent.AgentConfig(anomaly_threshold=float("inf"))


def contaminated(
    seed: int, hours: int, *, noise_c: float = 0.05
) -> tuple[HourlyData, torch.Tensor]:
    """Recorded data in which, in half of the 12-hour blocks, one random hour with the heat
    pump above 0.5 kW as the only heater delivered no heat (the house evolved with
    P_HP = 0) while the recorded power is the commanded one: isolated events, as a missed
    defrost or a glitch are. Returns the data and the (B, N) injected hours."""
    weather = random_weather(2, hours, seed=seed)
    u = random_actions(2, hours, seed=seed)
    gen = torch.Generator().manual_seed(seed + 1)
    blocks = hours // 12
    pick = torch.randint(0, 12, (2, blocks), generator=gen) + 12 * torch.arange(blocks)
    used = torch.rand(2, blocks, generator=gen) < 0.5
    bad = torch.zeros(2, hours, dtype=torch.bool)
    bad.scatter_(1, pick, used)
    bad &= (u[..., 0] > 0.5) & (u[..., 1] == 0)
    bad[:, -1] = False
    delivered = u.clone()
    delivered[..., 0] = torch.where(bad, 0.0, u[..., 0])
    truth = simulate_data(TRUE, weather, delivered, noise_c=noise_c, seed=seed)
    recorded = HourlyData.create(
        t_in_c=truth.t_in_c, t_out_c=truth.t_out_c, q_sol_wm2=truth.q_sol_wm2, u_kw=u
    )
    return recorded, bad


@pytest.mark.parametrize("seed", [3, 11])
def test_hours_without_heat_are_found_and_nothing_else(seed: int) -> None:
    data, bad = contaminated(seed, 24 * 14)
    flagged = anomalous_hours(TRUE, data)
    assert not bool((flagged & ~bad).any())  # every flagged hour was injected
    found = (flagged & bad).sum(1).to(torch.float64) / bad.sum(1)
    assert bool((found >= 0.85).all()), found
    assert not bool(anomalous_hours(TRUE, data, threshold=float("inf")).any())


@pytest.mark.parametrize("noise_c", [0.0, 0.05, 0.2])
def test_clean_synthetic_data_flag_nothing(noise_c: float) -> None:
    hours = 24 * 30
    data = simulate_data(
        TRUE, random_weather(2, hours, seed=9), random_actions(2, hours, seed=9),
        noise_c=noise_c, seed=9,
    )  # fmt: skip
    assert int(anomalous_hours(TRUE, data).sum()) == 0


def test_the_simulated_house_under_a_thermostat_flags_nothing() -> None:
    """A two-node house with internal gains and sensor noise, hourly means of a staged
    thermostat: innovations of 5–10 σ at the morning ramps, none a COP anomaly."""
    house = load_house(None)
    year = load_weather("greensboro")
    start_day, days = 11, 7
    t0 = 24.0 * (start_day - 1)
    telemetry = thermostat_history(
        TrueHouse.from_houses([house]), Environment(year, house.schedule), start_day, days
    )
    t_h = t0 + SIM_DT_H * np.arange(telemetry.t_in_c.shape[1])
    data = agent.data_from_series(hourly_series(t_h, telemetry, t0, t0 + 24.0 * days))
    params = ThermalParams.from_dicts([house.theta_state])
    heat_pump_hours = int(((data.u_kw[0, :-1, 0] > 0) & data.valid_transitions()[0]).sum())
    assert heat_pump_hours > 50
    assert int(anomalous_hours(params, data).sum()) == 0


def test_the_first_fit_learns_without_them_and_predicts_like_a_clean_fit() -> None:
    data, bad = contaminated(3, 24 * 14)
    start, masked, flagged = warm_start(data)
    naive, _, none = warm_start(data, OFF)
    assert not bool(none.any()) and bool(flagged.any())
    assert not bool((flagged & ~bad).any())
    assert int(masked.mask.sum()) < int(data.mask.sum())
    # Judged on a clean week from the true house: 24-hour rollouts.
    hours = 24 * 7
    held = simulate_data(
        TRUE, random_weather(2, hours, seed=77), random_actions(2, hours, seed=77), seed=77
    )
    with torch.no_grad():
        mse_excluded = state_loss(start, held, 24)
        mse_naive = state_loss(naive, held, 24)
    assert bool((mse_excluded <= 0.1 * mse_naive).all()), (mse_excluded, mse_naive)
    assert bool((mse_excluded < 0.05).all())
    # The heat-pump response (C) stays near the truth; the naive fit's drifts further.
    err = lambda p: ((p.C - TRUE.C).abs() / TRUE.C).max()  # noqa: E731
    assert float(err(start)) < min(0.03, 0.5 * float(err(naive)))


def test_the_hourly_update_counts_them_and_learns_without_them() -> None:
    data, bad = contaminated(3, 24 * 14)
    window = data.take_hours(data.hours - 72, None)
    zero = torch.zeros(2, dtype=torch.long)
    upd = agent.update_state(TRUE, window, zero)
    plain = agent.update_state(TRUE, window, zero, OFF)
    expected = anomalous_hours(TRUE, window)
    assert not bool((expected & ~bad[:, -72:]).any())
    assert upd.anomalous_hours is not None and plain.anomalous_hours is not None
    assert upd.anomalous_hours.tolist() == expected.sum(1).tolist()
    assert bool((upd.anomalous_hours > 0).all()) and not bool(plain.anomalous_hours.any())
    # The candidate learned without them predicts the guard's held-out hours as well as
    # the true θ nearly does; the one learned with them is bent away from the house.
    assert bool((upd.result.loss_after <= 0.2 * plain.result.loss_after).all())
    err = lambda p: (p.C - TRUE.C).abs() / TRUE.C  # noqa: E731
    assert bool((err(upd.result.candidate) < err(plain.result.candidate)).all())


def test_exclude_hours_checks_its_shape() -> None:
    data, _ = contaminated(3, 48)
    with pytest.raises(LearningError, match="hours"):
        exclude_hours(data, torch.zeros(2, 47, dtype=torch.bool))
    masked = exclude_hours(data, torch.ones(2, 48, dtype=torch.bool))
    assert not bool(masked.mask.any())


def test_a_lasting_deficit_is_a_change_of_the_house_not_an_anomaly() -> None:
    """Eight hours in a row without the heat pump's heat (a dead compressor, an open
    window): not hidden as anomalies, so the online guard sees the house has changed."""
    hours = 24 * 7
    weather = random_weather(2, hours, seed=5)
    u = random_actions(2, hours, seed=5, p_bh_on=0.0)
    delivered = u.clone()
    delivered[:, 100:108, 0] = 0.0
    truth = simulate_data(TRUE, weather, delivered, noise_c=0.05, seed=5)
    data = HourlyData.create(
        t_in_c=truth.t_in_c, t_out_c=truth.t_out_c, q_sol_wm2=truth.q_sol_wm2, u_kw=u
    )
    assert not bool(anomalous_hours(TRUE, data)[:, 95:115].any())
    once = u.clone()
    once[:, 100, 0] = 0.0
    recorded = u.clone()
    recorded[:, 100, 0] = 3.0  # one hour of full power recorded, none delivered
    lone = HourlyData.create(
        t_in_c=simulate_data(TRUE, weather, once, noise_c=0.05, seed=5).t_in_c,
        t_out_c=truth.t_out_c, q_sol_wm2=truth.q_sol_wm2, u_kw=recorded,
    )  # fmt: skip
    assert anomalous_hours(TRUE, lone)[:, 95:115].nonzero()[:, 1].tolist() == [5, 5]
