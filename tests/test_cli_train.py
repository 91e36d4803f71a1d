"""``bldgctl train`` on a small telemetry CSV generated from the model."""

from __future__ import annotations

import json
import math
from datetime import datetime, timedelta, timezone
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from controller.learning.synthetic import random_weather, reactive_thermostat
from controller.model.params import STATE_NAMES, ParamBounds, ThermalParams
from controller.model.thermal import simulate_hours
from service.cli.main import _register, app
from service.cli.train import COLUMNS
from service.core.units import INDOOR, OUTDOOR, TemperatureKind, celsius_problem, fahrenheit_message

DAYS = 4
HEADER = "ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw"


@pytest.fixture(scope="module")
def runner() -> CliRunner:
    _register()
    return CliRunner()


def write_telemetry(path: Path, *, eta: float = 0.95, seed: int = 0) -> Path:
    """5-minute telemetry of a simulated house under a noisy reactive thermostat.

    The house is stepped every 5 minutes (exact ZOH) with the powers held for the hour;
    the backup heater runs in 30 % of the hours so that η is excited.
    """
    hours = 24 * DAYS
    true = ThermalParams.create(C=8.0, R_m=1.5, R_out=5.0, T_m=20.0, eta=eta, alpha=3.0)
    weather = random_weather(1, hours, seed=seed)
    local_h = torch.arange(hours) % 24
    target = torch.where((local_h >= 6) & (local_h < 22), 21.0, 18.0).to(torch.float64)[None]
    _, u = reactive_thermostat(true, weather, target)
    gen = torch.Generator().manual_seed(seed)
    u[..., 0] = (u[..., 0] + 0.4 * torch.randn(1, hours, generator=gen, dtype=torch.float64)).clamp(
        0, 3
    )
    u[..., 1] = torch.where(
        torch.rand(1, hours, generator=gen, dtype=torch.float64) < 0.3, 2.0, 0.0
    )

    def every_5_min(t: torch.Tensor) -> torch.Tensor:
        return t.repeat_interleave(12, dim=1)

    x0 = torch.tensor([20.0], dtype=torch.float64)
    x = simulate_hours(
        true,
        x0,
        every_5_min(u),
        every_5_min(weather.t_out_c),
        every_5_min(weather.q_sol_wm2),
        dt_h=1 / 12,
    )
    x = torch.cat([x0[:, None], x[:, :-1]], dim=1)  # the temperature at each sample time
    x = x + 0.02 * torch.randn(x.shape, generator=gen, dtype=torch.float64)
    start = datetime(2024, 1, 1, tzinfo=timezone(timedelta(hours=-5)))
    lines = [HEADER]
    for i in range(hours * 12):
        k = i // 12
        lines.append(
            f"{(start + timedelta(minutes=5 * i)).isoformat()},{float(x[0, i]):.4f},"
            f"{float(weather.t_out_c[0, k]):.3f},{float(weather.q_sol_wm2[0, k]):.2f},"
            f"{float(u[0, k, 0]):.4f},{float(u[0, k, 1]):.4f}"
        )
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


FAST = ["--epochs", "3", "--sysid-iter", "10"]


def test_train_writes_physical_params_losses_and_identifiability(
    runner: CliRunner, tmp_path: Path
) -> None:
    csv = write_telemetry(tmp_path / "telemetry.csv")
    out = tmp_path / "params.json"
    result = runner.invoke(app, ["train", "--telemetry", str(csv), "--out", str(out), *FAST])
    assert result.exit_code == 0, result.output
    assert "L_state" in result.stdout and "L_action" in result.stdout
    assert f"wrote {out}" in result.stdout
    doc = json.loads(out.read_text())
    assert doc["published"] is True and doc["violations"] == []
    params = ThermalParams.from_dicts([doc["theta_state"]])
    assert bool(ParamBounds().contains(params)[0])
    assert all(doc["theta_cost"][n] > 0 for n in ("O", "R1", "R2"))
    assert set(doc["identifiability"]) == set(STATE_NAMES)
    for entry in doc["identifiability"].values():
        assert set(entry) == {"value", "rel_se", "identified", "at_bound", "ci95", "determined"}
        lo, hi = entry["ci95"]
        assert lo <= entry["value"] <= hi
    # C responds to every heat-pump hour and is well determined by 4 days of data.
    assert doc["identifiability"]["C"]["identified"] is True
    losses = doc["losses"]
    assert len(losses["history"]["state_c2"]) == 4
    assert all(
        math.isfinite(losses[k]) for k in ("state_multi_step_c2", "state_one_step_c2", "action_kw2")
    )
    # The 24-h rollout error of a model fitted to exact physics is small (°C²).
    assert losses["state_multi_step_c2"] < 0.1
    assert doc["data"]["hours"] == 24 * DAYS and doc["data"]["windows"] >= 2
    assert doc["options"]["param"] == "bounded"


def test_unconstrained_impossible_params_are_not_published(
    runner: CliRunner, tmp_path: Path
) -> None:
    """A disconnected backup heater (η = 0): the paper's parameterisation lands outside
    the physical range; the command writes them as unpublished and exits 3."""
    csv = write_telemetry(tmp_path / "dead.csv", eta=0.0, seed=1)
    out = tmp_path / "params.json"
    args = ["train", "--telemetry", str(csv), "--out", str(out), "--param", "unconstrained", *FAST]
    result = runner.invoke(app, args)
    assert result.exit_code == 3, result.output
    assert "not published" in result.stderr and "eta=" in result.stderr
    doc = json.loads(out.read_text())
    assert doc["published"] is False and doc["theta_state"] is None
    assert doc["unpublished_theta_state"]["eta"] < 0.05
    bounded = runner.invoke(app, ["train", "--telemetry", str(csv), "--out", str(out), *FAST])
    assert bounded.exit_code == 0, bounded.output
    assert json.loads(out.read_text())["theta_state"]["eta"] >= 0.05


def _error(runner: CliRunner, args: list[str]) -> tuple[int, str]:
    result = runner.invoke(app, ["train", *args])
    return result.exit_code, result.stderr.strip()


@pytest.mark.parametrize(
    ("content", "needle"),
    [
        ("ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw\n", "--telemetry: missing column(s) p_bh_kw"),
        (HEADER + "\n", "--telemetry: no data rows"),
        (HEADER + "\n2024-01-01T00:00:00,20,0,0,1,0\n", "ts: line 2: must carry a UTC offset"),
        (HEADER + "\n2024-01-01T00:00:00Z,20,cold,0,1,0\n", "t_out_c: line 2: not a number"),
        (HEADER + "\n2024-01-01T00:00:00Z,20,0,0,-1,0\n", "p_hp_kw: line 2: -1 outside"),
        (
            HEADER + "\n2024-01-01T00:00:00Z,200,0,0,1,0\n",
            "t_in_c: line 2: 200 outside [-30, 45] °C",
        ),
        (
            HEADER + "\n2024-01-01T00:00:00Z,20,-61,0,1,0\n",
            "t_out_c: line 2: -61 outside [-60, 50] °C",
        ),
        (HEADER + "\n2024-01-01T00:00:00Z,20,0,0,1,0\n", "usable hour-to-hour transitions"),
    ],
)
def test_bad_csv_gives_one_line_naming_the_field(
    runner: CliRunner, tmp_path: Path, content: str, needle: str
) -> None:
    csv = tmp_path / "bad.csv"
    csv.write_text(content, encoding="utf-8")
    code, err = _error(runner, ["--telemetry", str(csv), "--out", str(tmp_path / "p.json")])
    assert code != 0
    assert len(err.splitlines()) == 1 and err.startswith("error:"), err
    assert needle in err
    assert not (tmp_path / "p.json").exists()


@pytest.mark.parametrize(
    ("option", "value"),
    [
        ("--lr", "-1"),
        ("--lam", "x"),
        ("--epochs", "2.5"),
        ("--param", "free"),
        ("--p-hp-max-kw", "0"),
    ],
)
def test_bad_option_gives_one_line_naming_it(
    runner: CliRunner, tmp_path: Path, option: str, value: str
) -> None:
    csv = write_telemetry(tmp_path / "t.csv")
    code, err = _error(runner, ["--telemetry", str(csv), option, value])
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith(f"error: {option}:"), err


def test_missing_file_is_one_line(runner: CliRunner, tmp_path: Path) -> None:
    code, err = _error(runner, ["--telemetry", str(tmp_path / "nope.csv")])
    assert code == 2 and err.startswith("error: --telemetry: cannot read")


@pytest.mark.parametrize(
    ("row", "field", "kind"),
    [
        ("69.8,0,0,1,0", "t_in_c", INDOOR),  # a room at 21 °C sent in °F
        ("20,77,0,1,0", "t_out_c", OUTDOOR),  # a 25 °C afternoon sent in °F
        ("45.5,0,0,1,0", "t_in_c", INDOOR),  # just above the indoor range
    ],
)
def test_a_fahrenheit_column_is_rejected_saying_so(
    runner: CliRunner, tmp_path: Path, row: str, field: str, kind: TemperatureKind
) -> None:
    """The service's °C ranges and °F rule (service.core.units), as telemetry ingest applies
    them."""
    csv = tmp_path / "f.csv"
    csv.write_text(f"{HEADER}\n2024-01-01T00:00:00Z,{row}\n", encoding="utf-8")
    code, err = _error(runner, ["--telemetry", str(csv), "--out", str(tmp_path / "p.json")])
    value = float(row.split(",")[COLUMNS.index(field) - 1])
    assert code == 2 and len(err.splitlines()) == 1, err
    assert err == f"error: {field}: line 2: " + fahrenheit_message(
        value, kind.high_c, "convert the column to °C"
    )
    assert f"{(value - 32) * 5 / 9:.1f} °C" in err and "looks like °F" in err
    # The same value is refused by the service's ingest too, for the same reason.
    assert celsius_problem(value, kind) == fahrenheit_message(value, kind.high_c)


def test_the_temperature_ranges_are_the_services(runner: CliRunner, tmp_path: Path) -> None:
    """Values just inside the service's ranges pass the range check (the run then stops
    later, for too little data), just outside they are refused naming the range."""
    for field, kind in (("t_in_c", INDOOR), ("t_out_c", OUTDOOR)):
        for value, ok in ((kind.low_c, True), (kind.high_c, True), (kind.low_c - 0.5, False)):
            cells = {"t_in_c": 20.0, "t_out_c": 0.0, field: value}
            csv = tmp_path / "r.csv"
            csv.write_text(
                f"{HEADER}\n2024-01-01T00:00:00Z,{cells['t_in_c']},{cells['t_out_c']},0,1,0\n",
                encoding="utf-8",
            )
            code, err = _error(runner, ["--telemetry", str(csv), "--out", str(tmp_path / "p")])
            assert code != 0
            expected = f"{field}: line 2: {value:g} outside [{kind.low_c:g}, {kind.high_c:g}] °C"
            assert (expected in err) is not ok, err
