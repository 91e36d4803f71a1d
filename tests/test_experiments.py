"""The paper's experiments, run tiny: outputs written, bounds respected where promised."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose
from typer.testing import CliRunner

from controller.agent.hourly import AgentConfig
from controller.experiments.calibration import (
    CalibrationExperimentConfig,
    run_calibration_experiment,
)
from controller.experiments.calibration_plots import (
    kpi_table_markdown,
    write_calibration_plots,
)
from controller.experiments.sysid import (
    SysIdExperiment,
    SysIdExperimentConfig,
    run_sysid_experiment,
)
from controller.experiments.sysid_online import l_sysid
from controller.learning import ImitationConfig, InitialCalibrationConfig
from controller.learning.shaping import ShapedCalibrationConfig
from controller.model.params import ParamBounds, ThermalParams
from controller.sim.house import load_house
from controller.sim.learned import LearnedOptions
from controller.sim.weather import load_weather
from service.cli.main import _register, app

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TINY_SYSID = SysIdExperimentConfig(
    history_days=2, online_days=1, seeds=2, imitation_epochs=3, steps_per_hour=3
)


@pytest.fixture(scope="module")
def runner() -> CliRunner:
    _register()
    return CliRunner()


@pytest.fixture(scope="module")
def sysid_result() -> SysIdExperiment:
    house = load_house()
    return run_sysid_experiment(
        house.thermal_params(),
        (house.p_hp_max_kw, house.p_bh_max_kw),
        load_weather("greensboro"),
        house.schedule,
        TINY_SYSID,
        cop=house.cop(),
    )


def test_l_sysid_is_the_range_normalised_squared_error() -> None:
    bounds = ParamBounds()
    truth = ThermalParams.create(C=3.0, R_m=1.5, R_out=4.0, T_m=20.0, eta=0.99, alpha=3.0)
    low, high = bounds.low_high()
    off = truth.stack()[0] + 0.1 * (high - low) * torch.tensor([1, 0, 0, 0, -1, 0])
    assert_allclose(float(l_sysid(off, truth.stack()[0], bounds)), 0.02, rtol=1e-12)
    assert float(l_sysid(truth.stack()[0], truth.stack()[0], bounds)) == 0.0


def test_bounded_never_leaves_the_bounds_and_unconstrained_can(
    sysid_result: SysIdExperiment,
) -> None:
    bounded, free = sysid_result.runs["bounded"], sysid_result.runs["unconstrained"]
    hours = 24 * TINY_SYSID.online_days
    assert bounded.theta.shape == (hours + 1, 2 + TINY_SYSID.seeds, 6)
    assert bounded.inside.all()
    low, high = ParamBounds().low_high()
    assert (bounded.theta >= low.numpy()).all() and (bounded.theta <= high.numpy()).all()
    # Adam on the physical values has nothing to stop it: some condition leaves the box.
    assert not free.inside.all()
    summary = sysid_result.summary()
    assert summary["runs"]["bounded"]["any_left_bounds"] is False
    assert summary["runs"]["unconstrained"]["any_left_bounds"] is True
    json.dumps(summary, allow_nan=False)


def test_conditions_share_the_start_and_seeds_start_inside(sysid_result: SysIdExperiment) -> None:
    run = sysid_result.runs["bounded"]
    assert run.conditions[:2] == ("imitation", "imitation+exploration")
    assert_allclose(run.theta[0, 0], run.theta[0, 1])
    seeds = sysid_result.runs["unconstrained"].theta[0, 2:]
    assert_allclose(seeds, run.theta[0, 2:])  # the same random starts for both
    # Online learning lowers the state loss of the imitation start on noise-free data.
    assert np.nanmean(run.l_state[-1]) < np.nanmean(run.l_state[0])


def test_experiment_sysid_command_writes_summary_and_plots(
    runner: CliRunner, tmp_path: Path
) -> None:
    out = tmp_path / "sysid"
    args = ["experiment", "sysid", "--out", str(out), "--days", "1", "--history-days", "2"]
    result = runner.invoke(app, [*args, "--seeds", "1", "--imitation-epochs", "2"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["runs"]) == {"unconstrained", "bounded"}
    assert set(summary["runs"]["bounded"]["conditions"]) == {
        "imitation",
        "imitation+exploration",
        "seed 0",
    }
    assert summary["online_hours"] == 24
    for kind in ("bounded", "unconstrained"):
        assert (out / f"sysid_{kind}.png").read_bytes()[:8] == PNG_MAGIC


def test_experiment_sysid_rejects_bad_options(runner: CliRunner, tmp_path: Path) -> None:
    result = runner.invoke(app, ["experiment", "sysid", "--days", "0", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "--days" in result.output


LIGHT = LearnedOptions(
    window_h=48,
    agent=AgentConfig(
        imitation=ImitationConfig(epochs=3),
        calibration=InitialCalibrationConfig(max_iter=15, o_multipliers=(1.0,)),
        calibration_windows=2,
    ),
    shaping=ShapedCalibrationConfig(max_iter=10, o_multipliers=(1.0,), linear_fractions=(0.1,)),
)


@pytest.mark.slow
def test_calibration_experiment_runs_compares_and_sweeps(tmp_path: Path) -> None:
    config = CalibrationExperimentConfig(
        days=1,
        warmup_h=2,
        history_days=3,
        w_c_sweep=(0.02, 2.0),
        cost_forms=("paper",),
        learned=LIGHT,
    )
    house = load_house()
    result = run_calibration_experiment(house, load_weather("greensboro"), config)
    assert list(result.runs) == [
        "thermostat",
        "oracle",
        "imitation",
        "mpc-initial (paper)",
        "mpc-online (paper)",
    ]
    for run in result.runs.values():
        # The daily costs add up to the run's cost (one whole day here).
        assert_allclose(run.daily_cost_usd.sum(), run.kpis.cost_usd, rtol=1e-9)
    online = result.runs["mpc-online (paper)"].parameters
    assert online is not None and len({row["O"] for row in online}) > 1
    sweep = result.sweep["paper"]
    assert sweep[2.0].kpis.discomfort_degch < sweep[0.02].kpis.discomfort_degch
    assert sweep[2.0].kpis.energy_kwh > sweep[0.02].kpis.energy_kwh
    summary = result.summary()
    json.dumps(summary, allow_nan=False)
    assert summary["findings"]["w_c sweep (paper)"]["discomfort_strictly_decreases"] is True
    assert "vs_oracle_pct" in summary["findings"]["cost mpc-initial (paper)"]
    table = kpi_table_markdown(result)
    assert table.count("\n") == 2 + len(result.runs)
    paths = write_calibration_plots(result, tmp_path)
    assert {p.name for p in paths} == {"calibration_paper.png", "daily_cost.png", "wc_sweep.png"}
    for path in paths:
        assert path.read_bytes()[:8] == PNG_MAGIC


def test_experiment_calibration_command_writes_its_files(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "cal"
    args = ["experiment", "calibration", "--out", str(out), "--days", "1", "--history-days", "3"]
    args += ["--sweep", "", "--cost-forms", "paper", "--no-references", "--warmup-hours", "1"]
    result = runner.invoke(app, [*args, "--imitation-epochs", "2", "--calibration-iter", "5"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["runs"]) == {"imitation", "mpc-initial (paper)", "mpc-online (paper)"}
    assert summary["w_c_sweep"] == {}
    assert (out / "kpis.md").read_text().startswith("| controller |")
    for name in ("calibration_paper.png", "daily_cost.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC


def test_experiment_calibration_rejects_an_unknown_cost_form(
    runner: CliRunner, tmp_path: Path
) -> None:
    args = ["experiment", "calibration", "--cost-forms", "cubic", "--out", str(tmp_path)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and "--cost-forms" in result.output
