"""`bldgctl buildings create|list|show|patch`: the API's fields and checks, one-line
errors with a non-zero exit, audited changes; keys can then be made for the building."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli.main import _register, app
from service.db.engine import make_engine
from service.db.session import make_sessionmaker
from service.repo.audit import list_audit

_register()
WORK = [21.0 if 6 <= h < 22 else 18.0 for h in range(24)]
REST = [20.0 if 8 <= h < 23 else 17.0 for h in range(24)]


@pytest.fixture
def db(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    url = f"sqlite:///{tmp_path / 'b.db'}"
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", url)
    return url


def run(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(app, list(args))
    return result.exit_code, result.stdout, result.stderr


CREATE = ("buildings", "create", "--id", "house-1", "--name", "Home", "--timezone",
          "Europe/Berlin", "--p-hp-max-kw", "3", "--p-bh-max-kw", "6")  # fmt: skip


def test_create_list_show_patch_then_a_key(db: str) -> None:
    code, out, err = run(*CREATE, "--set", "w_e_usd_per_kwh=0.3")
    assert code == 0, err
    body = json.loads(out)
    assert body["id"] == "house-1" and body["w_e_usd_per_kwh"] == 0.3
    assert len(body["comfort_schedule_c"]) == 24
    assert "72 h" in err and "BLDGCTL_CYCLE_MIN_HISTORY_H" in err
    code, out, _ = run("buildings", "list")
    assert code == 0 and "house-1" in out and "Europe/Berlin" in out
    schedule = json.dumps({"weekdays": WORK, "weekend": REST})
    code, out, err = run("buildings", "patch", "house-1", "--comfort-schedule", schedule,
                         "--set", "comfort_band_c=0.5")  # fmt: skip
    assert code == 0, err
    body = json.loads(out)
    assert body["comfort_schedule_c"]["sat"] == REST and body["comfort_band_c"] == 0.5
    code, out, _ = run("buildings", "show", "house-1")
    assert code == 0 and json.loads(out)["comfort_schedule_c"]["mon"] == WORK
    engine = make_engine(db)
    with make_sessionmaker(engine)() as s:
        settings = {e.setting for e in list_audit(s, building_id="house-1")}
    engine.dispose()
    assert {"comfort_schedule_c", "comfort_band_c"} <= settings
    code, out, err = run("keys", "create", "--role", "gateway", "--building", "house-1")
    assert code == 0, err


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--set", "comfort_schedule_c=[21]"), "comfort_schedule_c: "),
        (("--comfort-schedule", "[69.8" + ", 69.8" * 23 + "]"), "°F"),
        (("--set", "hp_min_kw=4"), "hp_min_kw: must not exceed p_hp_max_kw"),
        (("--set", "colour=1"), "colour"),
        (
            (
                "--set",
                'theta_state={"C": 1000, "R_m": 1, "R_out": 4, "T_m": 20, "eta": 1, "alpha": 1}',
            ),
            "theta_state.C",
        ),
    ],
)
def test_create_refuses_what_the_api_refuses(db: str, args: tuple[str, ...], words: str) -> None:
    code, out, err = run(*CREATE, *args)
    assert code == 2 and out == ""
    assert err.startswith("error: ") and words in err and len(err.strip().splitlines()) == 1
    assert run("buildings", "show", "house-1")[0] == 1


def test_errors_of_show_patch_and_a_duplicate(db: str) -> None:
    code, _, err = run("buildings", "show", "nope")
    assert code == 1 and err.startswith("error: ") and "nope" in err
    assert run(*CREATE)[0] == 0
    code, _, err = run(*CREATE)
    assert code == 1 and "already exists" in err
    code, _, err = run("buildings", "patch", "house-1", "--set", "comfort_band_c=9")
    assert code == 2 and err.startswith("error: comfort_band_c")
    code, _, err = run("buildings", "patch", "house-1", "--comfort-schedule", '{"weekdays": []}')
    assert code == 2 and "comfort_schedule_c" in err
    code, _, err = run("buildings", "patch", "house-1")
    assert code == 2 and "nothing to change" in err
