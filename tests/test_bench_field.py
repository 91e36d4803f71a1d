"""bench/field.py: the goals, the subset flags, and one small cell end to end."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).parent / "data"


def _bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_field", ROOT / "bench" / "field.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_field"] = module
    spec.loader.exec_module(module)
    return module


field = _bench()


def _rows(ours: float, base: float, best: float, t_min: float, fell: int) -> dict:
    row = {"energy_kwh": 1.0, "backup_kwh": 0.0, "discomfort_degch": 0.0, "fallback_hours": 0}
    return {
        "bldgctl": {**row, "cost_usd": ours, "t_min_c": t_min, "fallback_hours": fell,
                    "hours_outside_outages": 332},
        "thermostat": {**row, "cost_usd": base, "t_min_c": 17.0},
        "oracle": {**row, "cost_usd": best, "t_min_c": 17.0},
    }  # fmt: skip


def test_goals_follow_the_issue() -> None:
    eq7 = field.Cell("two-node", "severe", "eq7", "setpoint")
    met = field.goals(eq7, _rows(95.0, 100.0, 90.0, 15.6, 6), 16.0)
    assert all(met.values()), met
    missed = field.goals(eq7, _rows(101.0, 100.0, 90.0, 15.4, 7), 16.0)
    assert not any(missed.values()), missed
    # Within 20 % of the oracle off the defaults, 10 % with them.
    energy = field.Cell("two-node", "severe", "energy", "setpoint")
    assert field.goals(energy, _rows(95.0, 100.0, 80.0, 17.0, 0), 16.0)["within 20 % of the oracle"]
    assert not field.goals(eq7, _rows(95.0, 100.0, 80.0, 17.0, 0), 16.0)[
        "within 10 % of the oracle"
    ]


def test_a_bad_axis_value_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit, match="--climates: expected a subset of mild,cold,severe"):
        field.main(["--climates", "tropical"])
    with pytest.raises(SystemExit, match="--path api: only the eq7 tariff"):
        field.main(["--path", "api", "--tariffs", "tou"])


@pytest.mark.slow
def test_one_cell_runs_and_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # The January excerpts stand in for the full EPW files (the cell needs days 11–16).
    weather = tmp_path / "weather"
    weather.mkdir()
    (weather / field.CLIMATES["severe"][0]).symlink_to(DATA / "stockholm_january.epw")
    out = tmp_path / "cells.json"
    args = ["--houses", "two-node", "--climates", "severe", "--tariffs", "energy"]
    args += ["--gateways", "setpoint", "--days", "1", "--history-days", "3"]
    args += ["--weather-dir", str(weather), "--json", str(out)]
    assert field.main(args) == 0
    printed = capsys.readouterr()
    assert "two-node/severe/energy/setpoint" in printed.out and "[1/1]" in printed.err
    document = json.loads(out.read_text())
    (cell,) = document["cells"]
    assert cell["cell"] == {"house": "two-node", "climate": "severe", "tariff": "energy",
                            "gateway": "setpoint"}  # fmt: skip
    assert cell["field"]["gateway"] == "setpoint" and cell["field"]["lost"]["fraction"] == 0.03
    rows = cell["controllers"]
    assert set(rows) == {"bldgctl", "thermostat", "oracle"}
    assert rows["oracle"]["cost_usd"] <= rows["thermostat"]["cost_usd"]
    modes = rows["bldgctl"]["setpoint_modes"]
    assert sum(modes.values()) == 24 - rows["bldgctl"]["outage_hours"]
    assert len(cell["goals"]) == 4 and cell["wall_s"] > 0


def test_earlier_json_prints_and_renders_markdown(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cell = field.Cell("example", "mild", "eq7", "power")
    rows = _rows(95.0, 100.0, 90.0, 17.0, 0)
    document = {"cells": [{"cell": cell.__dict__, "controllers": rows, "wall_s": 12.0,
                           "goals": field.goals(cell, rows, 16.0)}]}  # fmt: skip
    path = tmp_path / "cells.json"
    path.write_text(json.dumps(document))
    md = tmp_path / "cells.md"
    assert field.main(["--from-json", str(path), "--markdown", str(md)]) == 0
    assert "vs thermostat -5.0 %, vs oracle +5.6 %" in capsys.readouterr().out
    lines = md.read_text().splitlines()
    assert len(lines) == 3 and lines[2].startswith("| example | mild | eq7 | power | 95.00")
    assert "| 4/4 | 12 |" in lines[2]
