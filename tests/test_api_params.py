"""GET …/params and …/params/history: units, bounds, identifiability, losses, paging."""

from __future__ import annotations

from typing import Any

from conftest import auth
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.params import STATE_NAMES, STATE_UNITS, ParamBounds
from service.repo.params import add_param_version

URL = "/v1/buildings/house-1/params"
THETA = {"C": 5.0, "R_m": 1.0, "R_out": 8.0, "T_m": 20.0, "eta": 0.95, "alpha": 3.0}


def _add(app: FastAPI, n: int) -> None:
    with app.state.sessionmaker() as s:
        for k in range(n):
            add_param_version(
                s, building_id="house-1", theta_state={**THETA, "C": 5.0 + k},
                theta_cost={"O": 1.0, "R1": 0.1, "R2": 0.2 + k},
                losses={"state": 0.01 * k, "action": 0.5},
                identifiability={"C": {"relative_std": 0.1}, "T_m": {"relative_std": 2.0}},
                reason=f"learned {k}", created_ts=1_700_000_000 + k,
            )  # fmt: skip
        s.commit()


def test_current_params_with_units_bounds_and_identifiability(
    client: TestClient, app: FastAPI, building: dict[str, Any], operator_key: str
) -> None:
    op = auth(operator_key)
    assert client.get(URL, headers=op).status_code == 404
    _add(app, 3)
    body = client.get(URL, headers=op).json()
    assert body["version"] == 3 and body["reason"] == "learned 2"
    assert body["updated_at"] == "2023-11-14T22:13:22Z"
    assert list(body["theta_state"]) == list(STATE_NAMES)
    for name in STATE_NAMES:
        entry = body["theta_state"][name]
        assert entry["unit"] == STATE_UNITS[name]
        assert entry["bounds"] == list(ParamBounds().ranges[name])
    assert body["theta_state"]["C"]["value"] == 7.0
    assert body["theta_cost"]["R2"] == {"value": 2.2, "unit": "1/kW²"}
    assert body["identifiability"]["T_m"] == {"relative_std": 2.0}
    assert body["losses"] == {"state": 0.02, "action": 0.5}


def test_history_is_newest_first_and_paged(
    client: TestClient, app: FastAPI, building: dict[str, Any], operator_key: str
) -> None:
    op = auth(operator_key)
    _add(app, 5)
    page = client.get(URL + "/history", headers=op, params={"limit": 2}).json()
    versions = [v["version"] for v in page["versions"]]
    while page["next"]:
        page = client.get(page["next"], headers=op).json()
        versions += [v["version"] for v in page["versions"]]
    assert versions == [5, 4, 3, 2, 1]
    bad = client.get(URL + "/history", headers=op, params={"limit": 0})
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "limit"
