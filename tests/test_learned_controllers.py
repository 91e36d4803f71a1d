"""Learned controllers in closed loop: the service's agent on the simulated house, tiny."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from numpy.testing import assert_allclose
from typer.testing import CliRunner

from controller.agent.hourly import AgentConfig
from controller.kpis import CostWeights, compute_kpis
from controller.learning import ImitationConfig, InitialCalibrationConfig, SysIdConfig
from controller.learning.shaping import ShapedCalibrationConfig
from controller.model.params import COST_NAMES, STATE_NAMES
from controller.sim.closed_loop import ClosedLoopResult, Environment, run_closed_loop
from controller.sim.controllers import controller_names
from controller.sim.house import load_house
from controller.sim.learned import (
    LearnedMpcController,
    LearnedOptions,
    build_learned_controller,
    hourly_series,
)
from controller.sim.simulator import TrueHouse
from controller.sim.weather import load_weather
from service.cli.main import _register, app

HOUSE = load_house()
WEATHER = load_weather("greensboro")
LIGHT = AgentConfig(
    sysid=SysIdConfig(optimizer="lm", epochs=5),
    sysid_starts=2,
    imitation=ImitationConfig(epochs=3),
    calibration=InitialCalibrationConfig(max_iter=15, o_multipliers=(1.0,)),
    calibration_windows=2,
)
SHAPING = ShapedCalibrationConfig(max_iter=15, o_multipliers=(1.0,), linear_fractions=(0.1,))
TINY = LearnedOptions(history_days=3, window_h=48, agent=LIGHT, shaping=SHAPING)


def _run(
    name: str, options: LearnedOptions, weights: CostWeights | None = None, days: float = 1.0
) -> tuple[LearnedMpcController, ClosedLoopResult]:
    weights = weights or CostWeights()
    truth = TrueHouse.from_houses([HOUSE])
    env = Environment(WEATHER, HOUSE.schedule)
    ctrl = build_learned_controller(name, [HOUSE], truth, env, weights, options)
    return ctrl, run_closed_loop(truth, env, ctrl, 11, days, warmup_h=2)


def test_learned_controllers_are_registered() -> None:
    assert {"imitation", "mpc-initial", "mpc-online"} <= set(controller_names())


def test_learned_state_stays_inside_the_bounds_every_hour() -> None:
    ctrl, result = _run("mpc-initial", TINY)
    frame = ctrl.trajectory()
    assert len(frame) == 24 + 2  # one row per hour, warm-up included
    for name in STATE_NAMES:
        assert (
            (frame[name] >= frame[f"{name}_low"]) & (frame[name] <= frame[f"{name}_high"])
        ).all()
    assert frame["accepted"].notna().sum() > 0  # the guard judged online updates
    # Initial calibration: θ_cost is fixed during the run.
    for name in COST_NAMES:
        assert frame[name].nunique() == 1
    assert compute_kpis(result, CostWeights()).cost_usd > 0


def test_mpc_online_changes_theta_cost_and_perfect_model_keeps_theta_state() -> None:
    ctrl, _ = _run("mpc-online", replace(TINY, perfect_model=True))
    frame = ctrl.trajectory()
    assert frame["O"].nunique() > 1 and frame["R2"].nunique() > 1
    true = HOUSE.theta_state
    for name in STATE_NAMES:
        assert_allclose(frame[name].to_numpy(), true[name])
    # The first hour's θ_cost is one projected Adam step (≤ 2·lr in log θ_cost per
    # component) away from the imitation θ_cost it starts from.
    assert ctrl.imitation_cost is not None
    start = ctrl.imitation_cost.stack().log().numpy()[0]
    first = np.log(frame[list(COST_NAMES)].to_numpy()[0])
    lr = TINY.agent.calibration_adam.lr
    assert 0 < np.abs(first - start).max() <= 2 * lr + 1e-9
    assert frame["reward_before_usd"].notna().all()


def test_imitation_keeps_the_imitation_theta_cost() -> None:
    ctrl, _ = _run("imitation", replace(TINY, perfect_model=True))
    frame = ctrl.trajectory()
    assert ctrl.imitation_cost is not None
    assert_allclose(
        frame[list(COST_NAMES)].to_numpy(),
        ctrl.imitation_cost.stack().numpy().repeat(len(frame), 0),
    )


def test_exploration_perturbs_the_applied_heat_pump_power() -> None:
    options = replace(TINY, perfect_model=True)
    plain, _ = _run("mpc-initial", options, days=0.5)
    noisy, _ = _run("mpc-initial", replace(options, explore_sigma_kw=1.0), days=0.5)
    a, b = plain.trajectory(), noisy.trajectory()
    assert not np.allclose(a["p_hp_kw"], b["p_hp_kw"])
    assert_allclose(a["p_bh_kw"].iloc[0], b["p_bh_kw"].iloc[0])  # the backup carries no noise
    assert (b["p_hp_kw"] >= 0).all() and (b["p_hp_kw"] <= HOUSE.p_hp_max_kw).all()


def test_shaped_cost_is_calibrated_and_planned_with() -> None:
    ctrl, result = _run("mpc-initial", replace(TINY, perfect_model=True, cost_form="shaped"))
    frame = ctrl.trajectory()
    assert {"S1", "S2", "offset_h06_c"} <= set(frame.columns)
    assert (frame[["S1", "S2"]] > 0).all().all()
    assert compute_kpis(result, CostWeights()).energy_kwh > 0


def test_discomfort_price_orders_discomfort_and_energy() -> None:
    options = replace(TINY, perfect_model=True)
    kpis = []
    for w_c in (0.02, 2.0):
        weights = CostWeights(w_c=w_c)
        _, result = _run("mpc-initial", options, weights)
        kpis.append(compute_kpis(result, weights))
    assert kpis[1].discomfort_degch < kpis[0].discomfort_degch
    assert kpis[1].energy_kwh > kpis[0].energy_kwh


def test_hourly_series_resamples_on_the_simulation_clock() -> None:
    truth = TrueHouse.from_houses([HOUSE])
    env = Environment(WEATHER, HOUSE.schedule)
    from controller.sim.thermostat import thermostat_history

    telemetry = thermostat_history(truth, env, 1, 1.0)
    t_h = -5.0 + np.arange(telemetry.t_in_c.shape[1]) / 12.0  # a clock before 1 January
    series = hourly_series(t_h, telemetry, -5.0, 19.0)
    assert len(series) == 24 and not series.missing.any()
    assert_allclose(series.channel("p_hp_kw")[0], telemetry.p_hp_kw[0, :12].mean())


def test_simulate_cli_writes_parameter_trajectories(tmp_path: Path) -> None:
    _register()
    out = tmp_path / "sim"
    args = ["simulate", "--controller", "mpc-online", "--perfect-model", "--days", "1"]
    args += ["--warmup-hours", "1", "--history-days", "3", "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    frame = pd.read_csv(out / "params.csv")
    assert {*STATE_NAMES, *COST_NAMES, "C_low", "C_high", "C_true"} <= set(frame.columns)
    assert len(frame) == 25
    assert (out / "params.png").read_bytes()[:4] == b"\x89PNG"
    learned = json.loads((out / "kpis.json").read_text())["learned"]
    assert learned["perfect_model"] is True and learned["calibration"] == "online"
    assert learned["theta_state_inside_bounds_every_hour"] is True


def test_simulate_cli_rejects_shaped_imitation(tmp_path: Path) -> None:
    _register()
    args = [
        "simulate",
        "--controller",
        "imitation",
        "--cost-form",
        "shaped",
        "--out",
        str(tmp_path),
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2 and "--cost-form" in result.output


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)
