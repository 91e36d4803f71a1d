"""``bldgctl simulate``: writes its files, compares controllers, and refuses bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pandas as pd
import pytest
from numpy.testing import assert_allclose
from typer.testing import CliRunner

from controller.kpis import CostWeights, compute_kpis
from controller.sim.controllers import simulate_controller
from controller.sim.house import example_house_path, load_house
from controller.sim.weather import load_weather
from service.cli.main import _register, app

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def runner() -> CliRunner:
    _register()
    return CliRunner()


def _assert_run_files(out: Path, controller: str) -> None:
    document = json.loads((out / "kpis.json").read_text())
    assert document["controller"] == controller
    assert document["comfort_assumptions"]["relative_humidity_pct"] == 50.0
    assert document["kpis"]["cost_usd"] > 0
    series = pd.read_csv(out / "timeseries.csv")
    assert len(series) == 288
    assert {"ts", "t_in_c", "target_c", "p_hp_kw", "p_bh_kw", "cost_cum_usd"} <= set(series)
    assert abs(series["cost_cum_usd"].iloc[-1] - document["kpis"]["cost_usd"]) < 0.5


def test_one_day_thermostat_run_writes_kpis_series_and_plots(
    runner: CliRunner, tmp_path: Path
) -> None:
    out = tmp_path / "run"
    result = runner.invoke(
        app, ["simulate", "--controller", "thermostat", "--days", "1", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    _assert_run_files(out, "thermostat")
    for name in ("temperature.png", "power.png", "cost.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC
    assert "thermostat" in result.output and "cost $" in result.output


def test_compare_prints_one_table_and_writes_it(runner: CliRunner, tmp_path: Path) -> None:
    out = tmp_path / "cmp"
    args = ["simulate", "--compare", "thermostat,oracle,mpc", "--days", "1"]
    args += ["--warmup-hours", "2", "--house", str(example_house_path()), "--out", str(out)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    table = json.loads((out / "comparison.json").read_text())
    assert list(table["controllers"]) == ["thermostat", "oracle", "mpc"]
    for name in table["controllers"]:
        _assert_run_files(out / name, name)
        assert name in result.output
    mpc = json.loads((out / "mpc" / "kpis.json").read_text())
    assert set(mpc["theta_cost"]) == {"O", "R1", "R2"}
    assert (out / "temperature.png").read_bytes()[:8] == PNG_MAGIC


@pytest.mark.parametrize(
    ("args", "option"),
    [
        (["--days", "0"], "--days"),
        (["--start-day", "400"], "--start-day"),
        (["--weather", "atlantis"], "--weather"),
        (["--controller", "pid9000"], "--controller"),
        (["--compare", "thermostat,nope"], "--compare"),
        (["--w-c", "-1"], "--w-c"),
        (["--theta-cost", "1,2"], "--theta-cost"),
        (["--warmup-hours", "0.5"], "--warmup-hours"),
        (["--house", "missing.json"], "--house"),
    ],
)
def test_bad_input_is_one_line_naming_the_option(
    runner: CliRunner, tmp_path: Path, args: list[str], option: str
) -> None:
    result = runner.invoke(app, ["simulate", *args, "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and option in lines[0], result.output
    assert "Traceback" not in result.output


def test_a_bad_house_file_names_the_field(runner: CliRunner, tmp_path: Path) -> None:
    house = json.loads(example_house_path().read_text())
    house["theta_state"]["R_out"] = -4.0
    path = tmp_path / "house.json"
    path.write_text(json.dumps(house))
    result = runner.invoke(app, ["simulate", "--house", str(path), "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    assert "--house" in result.output and "theta_state.R_out" in result.output


def test_simulate_controller_runs_one_house_by_name() -> None:
    result = simulate_controller("thermostat", load_house(), load_weather(), 40, 0.5)
    assert result.controller == "thermostat" and result.p_hp_kw.shape == (1, 144)
    assert len(result.telemetry.frame()) == 144
    assert compute_kpis(result, CostWeights()).energy_kwh > 0


def test_away_prints_the_return_temperature_comfort_target_and_energy(
    runner: CliRunner, tmp_path: Path
) -> None:
    """The away line against the run's own time series: energy of the steps starting in
    the period, the true temperature at its end and the comfort target from then on."""
    out = tmp_path / "away"
    args = ["simulate", "--controller", "oracle", "--days", "2", "--warmup-hours", "0"]
    result = runner.invoke(app, [*args, "--w-c", "2", "--away", "0.25:1.25@15", "--out", str(out)])
    assert result.exit_code == 0, result.output
    line = next(x for x in result.output.splitlines() if x.startswith("oracle: away at 15 °C"))
    found = re.search(
        r"mean (?P<mean>[\d.]+) °C, (?P<kwh>[\d.]+) kWh while away; at the return "
        r"(?P<ret>[\d.]+) °C \(comfort target (?P<comfort>[\d.]+) °C\)",
        line,
    )
    assert found is not None, line
    series = pd.read_csv(out / "timeseries.csv")
    t0_h = float(series["t_h"].iloc[0])
    start_h, end_h = t0_h + 6.0, t0_h + 30.0
    during = (series["t_h"] >= start_h - 1e-6) & (series["t_h"] < end_h - 1e-6)
    kwh = float((series["p_hp_kw"] + series["p_bh_kw"])[during].sum() / 12.0)
    at_end = (series["t_h"] - end_h).abs().idxmin()
    assert_allclose(float(found["kwh"]), kwh, atol=0.006)
    assert_allclose(float(found["ret"]), series["t_in_c"].iloc[at_end], atol=0.006)
    assert_allclose(float(found["comfort"]), series["target_c"].iloc[at_end], atol=0.006)
    assert float(found["comfort"]) > 15.0
    features = json.loads((out / "kpis.json").read_text())["home_features"]
    assert_allclose(features["away0_kwh"], kwh, rtol=1e-9)


def test_field_run_with_a_setpoint_gateway_on_an_epw_excerpt(
    runner: CliRunner, tmp_path: Path
) -> None:
    out = tmp_path / "field"
    weather = str(Path(__file__).parent / "data" / "stockholm_january.epw")
    args = ["simulate", "--compare", "thermostat,oracle,mpc", "--days", "1", "--start-day", "15"]
    args += ["--warmup-hours", "0", "--house", "two-node", "--weather", weather, "--field"]
    args += ["--gateway", "setpoint", "--no-outages", "--sensor-seed", "7", "--out", str(out)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "forecast on (seed 0), sensor on (seed 7), lost on (seed 2), outages off" in (
        result.output
    )
    mpc = json.loads((out / "mpc" / "kpis.json").read_text())
    assert mpc["house"] == "two-node" and mpc["field"]["gateway"] == "setpoint"
    assert mpc["field"]["outages"] is None and mpc["field"]["sensor"]["seed"] == 7
    assert mpc["field_stats"]["steps"] == {"setpoint": 288}
    assert sum(mpc["field_stats"]["setpoint_modes"].values()) == 24
    oracle = json.loads((out / "oracle" / "kpis.json").read_text())
    assert "field_stats" not in oracle  # the oracle keeps perfect information
    series = pd.read_csv(out / "mpc" / "timeseries.csv")
    measured = series["t_in_measured_c"].to_numpy()
    assert_allclose(measured * 10, (measured * 10).round(), atol=1e-6)


@pytest.mark.parametrize(
    ("args", "option"),
    [(["--gateway", "modbus"], "--gateway"), (["--field", "--field-seed", "-1"], "--field-seed"),
     (["--field", "--outage-seed", "x"], "--outage-seed")],
)  # fmt: skip
def test_bad_field_options_are_one_line(
    runner: CliRunner, tmp_path: Path, args: list[str], option: str
) -> None:
    result = runner.invoke(app, ["simulate", *args, "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and option in lines[0], result.output
