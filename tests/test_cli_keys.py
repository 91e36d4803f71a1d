"""`bldgctl keys create|revoke|list` on the database directly; one-line errors; the key is
printed once on stdout (last line) and never logged."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
from typer.testing import CliRunner

from service.cli.main import _register, app
from service.db.engine import make_engine
from service.db.session import make_sessionmaker
from service.repo.buildings import create_building
from service.repo.keys import verify_key

_register()


@pytest.fixture
def db(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    url = f"sqlite:///{tmp_path / 'keys.db'}"
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", url)
    return url


def run(*args: str) -> tuple[int, str, str]:
    result = CliRunner().invoke(app, list(args))
    return result.exit_code, result.stdout, result.stderr


def test_create_on_a_fresh_database_then_list_and_revoke(
    db: str, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.DEBUG)
    code, out, _ = run("keys", "create", "--role", "operator", "--label", "first")
    assert code == 0
    token = out.strip().splitlines()[-1]
    key_id = token.split("_")[1]
    engine = make_engine(db)
    with make_sessionmaker(engine)() as s:
        row = verify_key(s, token=token)
        assert row is not None and row.role == "operator" and row.building_id is None
        assert row.key_hash != token
    code, listing, _ = run("keys", "list")
    assert code == 0 and key_id in listing and "first" in listing and token not in listing
    code, out, _ = run("keys", "revoke", key_id)
    assert code == 0 and key_id in out
    with make_sessionmaker(engine)() as s:
        assert verify_key(s, token=token) is None
    assert token not in caplog.text and token.split("_", 2)[2] not in caplog.text
    engine.dispose()


def test_building_scoped_keys(db: str) -> None:
    run("db", "upgrade")
    engine = make_engine(db)
    with make_sessionmaker(engine)() as s:
        create_building(s, building_id="h1", name="H", timezone="UTC", p_hp_max_kw=3, p_bh_max_kw=6)
        s.commit()
    code, out, _ = run("keys", "create", "--role", "gateway", "--building", "h1")
    assert code == 0
    with make_sessionmaker(engine)() as s:
        row = verify_key(s, token=out.strip().splitlines()[-1])
        assert row is not None and (row.role, row.building_id) == ("gateway", "h1")
    engine.dispose()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["keys", "create", "--role", "admin"], "--role must be one of"),
        (["keys", "create"], "--role must be one of"),
        (["keys", "create", "--role", "gateway"], "needs a building"),
        (["keys", "create", "--role", "homeowner", "--building", "nope"], "does not exist"),
        (["keys", "revoke", "deadbeef"], "no API key"),
    ],
)
def test_bad_input_is_one_line_and_non_zero(db: str, args: list[str], needle: str) -> None:
    code, out, err = run(*args)
    assert code != 0
    assert out == ""
    assert len(err.strip().splitlines()) == 1 and err.startswith("error:") and needle in err


def test_bad_database_url_is_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BLDGCTL_DATABASE_URL", "nosuchdb://x")
    code, _, err = run("keys", "list")
    assert code != 0 and len(err.strip().splitlines()) == 1


def test_list_is_paged_and_can_leave_out_revoked_keys(db: str) -> None:
    ids = []
    for k in range(5):
        code, out, _ = run("keys", "create", "--role", "operator", "--label", f"k{k}")
        assert code == 0
        ids.append(out.strip().splitlines()[-1].split("_")[1])
    assert run("keys", "revoke", ids[0])[0] == 0
    listed = []
    for offset in (0, 2, 4):
        code, page, _ = run("keys", "list", "--limit", "2", "--offset", str(offset))
        assert code == 0
        listed += [i for i in ids if i in page]
        assert ("--offset" in page) == (offset < 4), page
    assert sorted(listed) == sorted(ids)  # each key on exactly one page
    code, active, _ = run("keys", "list", "--active")
    assert code == 0 and ids[0] not in active and all(i in active for i in ids[1:])
