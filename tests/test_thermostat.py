"""The reactive PI thermostat: tracking in mild weather, staged backup, anti-windup."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd
import pytest
from numpy.testing import assert_allclose

from controller.model.schedule import ComfortSchedule
from controller.sim.closed_loop import Environment, Observation, run_closed_loop
from controller.sim.house import House, house_from_dict
from controller.sim.simulator import HouseSimulator, TrueHouse
from controller.sim.thermostat import ThermostatConfig, ThermostatController, thermostat_history
from controller.sim.weather import WeatherYear


def _house(c_m: float | None = 15.0, **state: float) -> House:
    theta = {"C": 4.0, "R_m": 2.0, "R_out": 3.5, "T_m": 19.5, "eta": 1.0, "alpha": 2.0}
    theta.update(state)
    raw: dict[str, Any] = {
        "theta_state": theta,
        "p_hp_max_kw": 2.0,
        "p_bh_max_kw": 4.0,
        "simulator": {"sensor_noise_std_c": 0.1, "internal_gains_kw": 0.3, "C_m": c_m},
    }
    return house_from_dict(raw)


def _weather(mean_c: float, swing_c: float) -> WeatherYear:
    hours = np.arange(8760.0)
    t_out = mean_c + swing_c * np.sin(2 * np.pi * (hours - 9.0) / 24.0)
    ghi = np.clip(500.0 * np.sin(2 * np.pi * (hours - 6.0) / 24.0), 0.0, None)
    return WeatherYear("synthetic", t_out, ghi)


@pytest.mark.parametrize("c_m", [None, 15.0])
def test_holds_the_daytime_target_within_half_a_degree_in_mild_weather(c_m: float | None) -> None:
    house = _house(c_m)
    truth = TrueHouse.from_houses([house])
    env = Environment(_weather(mean_c=9.0, swing_c=4.0), ComfortSchedule.day_night())
    controller = ThermostatController(truth.u_max_kw)
    result = run_closed_loop(truth, env, controller, 40, 2, warmup_h=12.0)
    clock = np.mod(result.t_h, 24.0)
    settled = (clock >= 8.0) & (clock < 22.0)  # two hours after the morning set-point step
    error = result.t_in_c[0, settled] - 21.0
    assert np.abs(error).max() <= 0.5
    assert abs(error.mean()) < 0.1
    # Mild weather: backup heat only speeds the recovery from the 06:00 set-point step.
    backup_on = result.p_bh_kw[0] > 0
    assert backup_on.any() and np.all(
        (clock[:-1][backup_on] >= 6.0) & (clock[:-1][backup_on] < 8.0)
    )


def test_large_errors_stage_in_backup_heat_and_small_ones_do_not() -> None:
    controller = ThermostatController(np.array([[2.0, 4.0]]), ThermostatConfig())
    env = Environment(_weather(5.0, 1.0), ComfortSchedule.from_config([21.0] * 24))
    sim = HouseSimulator(TrueHouse.from_houses([_house()]), env.weather, 0.0, 1, 20.0)

    def act(t_in_c: float) -> tuple[float, float]:
        obs = Observation(
            step=0,
            t_h=0.0,
            ts=pd.Timestamp("2023-01-01"),
            t_in_c=np.array([t_in_c]),
            t_out_c=np.array([5.0]),
            q_sol_wm2=np.array([0.0]),
            target_c=21.0,
            env=env,
            true_state=np.array([[t_in_c]]),
            history=sim.telemetry,
        )
        p_hp, p_bh = controller.act(obs)
        return float(p_hp[0]), float(p_bh[0])

    assert act(20.9)[1] == 0.0
    assert act(19.2) == (2.0, 2.0)  # 1.8 °C below: first stage, heat pump saturated
    assert act(18.0) == (2.0, 4.0)  # 3 °C below: both stages
    assert act(19.0)[1] == 4.0  # 2 °C: inside the second stage's hysteresis
    assert act(19.5)[1] == 2.0  # 1.5 °C: second stage off, first still on
    assert act(20.5)[1] == 0.0


def test_anti_windup_limits_overshoot_after_a_long_saturation() -> None:
    house = _house(None)
    truth = TrueHouse.from_houses([house])
    env = Environment(_weather(mean_c=0.0, swing_c=2.0), ComfortSchedule.from_config([21.0] * 24))
    config = ThermostatConfig(backup_bands_c=(50.0,))  # no backup: a long, saturated recovery
    result = run_closed_loop(
        truth, env, ThermostatController(truth.u_max_kw, config), 40, 1, t_in0_c=14.0
    )
    recovered = np.argmax(result.t_in_c[0] >= 20.8)
    assert recovered > 12  # the heat pump alone needs more than an hour from 14 °C
    assert result.t_in_c[0, recovered:].max() < 21.5


def test_history_is_thermostat_telemetry() -> None:
    truth = TrueHouse.from_houses([_house()])
    env = Environment(_weather(mean_c=5.0, swing_c=3.0), ComfortSchedule.day_night())
    history = thermostat_history(truth, env, start_day=300, days=1)
    frame = history.frame()
    assert len(frame) == 288
    assert frame["ts"].iloc[0].isoformat() == "2023-10-27T00:00:00+00:00"
    assert (frame["p_hp_kw"] >= 0).all() and (frame["p_hp_kw"] <= 2.0).all()
    assert_allclose(frame["t_out_c"], env.weather.t_out_at(24.0 * 299 + np.arange(288) / 12))
