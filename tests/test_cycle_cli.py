"""``bldgctl cycle`` and ``bldgctl replay`` on a fitted database."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from controller.units import HOUR_S
from service.cli.main import _register, app
from service.core.timeutil import iso
from service.db.engine import make_engine
from service.db.models import CycleRun
from service.db.session import make_sessionmaker
from tests.helpers.cycle import FAST, FIT_H


@pytest.fixture
def db(fitted_template: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    target = tmp_path / "db.sqlite"
    shutil.copyfile(fitted_template, target)
    url = f"sqlite:///{target}"
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", url)
    for name, value in FAST.items():
        monkeypatch.setenv(f"BLDGCTL_{name.upper()}", str(value))
    _register()
    return url


def test_cycle_prints_the_outcome_as_json(db: str) -> None:
    result = CliRunner().invoke(app, ["cycle", "--building", "h1", "--at", iso(FIT_H + HOUR_S)])
    assert result.exit_code == 0, result.output
    body = json.loads(result.stdout)
    assert body["hour"] == iso(FIT_H + HOUR_S) and body["source"] == "mpc"
    assert body["action"]["valid_from"] == iso(FIT_H + HOUR_S) and body["phases_s"]["solve"] > 0


def test_replay_runs_each_hour_in_order(db: str) -> None:
    result = CliRunner().invoke(
        app,
        [
            "replay",
            "--building",
            "h1",
            "--from",
            iso(FIT_H + HOUR_S),
            "--to",
            iso(FIT_H + 4 * HOUR_S),
        ],
    )
    assert result.exit_code == 0, result.output
    lines = result.stdout.strip().splitlines()
    assert [line.split()[0] for line in lines[:-1]] == [iso(FIT_H + k * HOUR_S) for k in (1, 2, 3)]
    assert lines[-1] == "3 mpc, 0 fallback hour(s)"
    engine = make_engine(db)
    with make_sessionmaker(engine)() as s:
        rows = s.execute(select(CycleRun.hour_ts, CycleRun.started_ts).order_by(CycleRun.hour_ts))
        stamped = [(int(h), int(t)) for h, t in rows]
    engine.dispose()
    # Each replayed hour is stamped as the live scheduler would have run it, at :02.
    assert stamped[1:] == [(FIT_H + k * HOUR_S, FIT_H + k * HOUR_S + 120) for k in (1, 2, 3)]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["cycle", "--building", "h1", "--at", "2024-01-01T00:00"], "--at: must carry"),
        (["cycle", "--building", "nope"], "does not exist"),
        (["replay", "--building", "h1", "--from", iso(FIT_H), "--to", iso(FIT_H)], "--to"),
    ],
)
def test_bad_input_is_one_line(db: str, args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, args)
    assert result.exit_code != 0
    assert result.output.startswith("error:") and message in result.output
    assert len(result.output.strip().splitlines()) == 1
