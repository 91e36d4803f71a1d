"""GET …/params and …/params/history: units, bounds, identifiability, losses, paging."""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.model.params import STATE_NAMES, STATE_UNITS, ParamBounds
from controller.units import HOUR_S
from service.core.timeutil import iso
from service.db.models import CycleRun, TelemetryHourly
from service.repo.params import add_param_version, add_param_versions, version_row
from tests.helpers.api import auth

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


FIT_UNTIL = 1_700_000_000 - 1_700_000_000 % HOUR_S  # an hour start


def _learned(
    app: FastAPI, runs: list[tuple[int, dict[str, Any] | None]], defrost: list[int]
) -> None:
    """An initial fit (2 of 120 hours anomalous) learned until FIT_UNTIL + 5 h, cycle run
    records ``(hour offset, learning)`` and hourly telemetry with defrost at ``defrost``
    hour offsets (from FIT_UNTIL − 10 h to FIT_UNTIL + 7 h)."""
    with app.state.sessionmaker() as s:
        fit = {"hours": 120, "anomalous_hours": 2, "state_one_step_c2": 0.01}
        rows = [
            version_row(building_id="house-1", version=1, theta_state=THETA, losses=fit,
                        reason="initial-fit", learned_until_ts=FIT_UNTIL),
            version_row(building_id="house-1", version=2, theta_state=THETA, losses={},
                        reason="online-update", learned_until_ts=FIT_UNTIL + 5 * HOUR_S),
        ]  # fmt: skip
        add_param_versions(s, rows=rows)
        for k, learning in runs:
            s.add(CycleRun(building_id="house-1", hour_ts=FIT_UNTIL + k * HOUR_S, started_ts=0,
                           finished_ts=0, source="mpc", reason="", param_version=2,
                           phases={}, learning=learning))  # fmt: skip
        for k in range(-10, 8):
            s.add(TelemetryHourly(building_id="house-1", hour_ts=FIT_UNTIL + k * HOUR_S,
                                  t_in_c=20.0, t_out_c=0.0, q_sol_wm2=0.0, p_hp_kw=1.0, p_bh_kw=0.0,
                                  coverage=1.0, n_samples=12, missing=False, computed_ts=0,
                                  defrost=k in defrost))  # fmt: skip
        s.commit()


def test_params_tell_the_hours_left_out_of_learning(
    client: TestClient, app: FastAPI, building: dict[str, Any], operator_key: str
) -> None:
    def update(n: int, status: str = "accepted") -> dict[str, Any]:
        return {"online_update": {"status": status, "anomalous_hours": n}}

    # The newest run with an update is hour 5 (hour 6 fell back and has none); defrost at
    # hours −3, 0 and 5 were learned over, the one at hour 7 is after learned_until.
    runs = [(1, update(4)), (3, update(6)), (5, update(1, "rejected")), (6, {"fallback": "x"})]
    _learned(app, runs, defrost=[-3, 0, 5, 7])
    body = client.get(URL, headers=auth(operator_key)).json()
    assert body["excluded_hours"] == {
        "last_update": {
            "hour": iso(FIT_UNTIL + 5 * HOUR_S), "status": "rejected", "anomalous_hours": 1,
        },
        "initial_fit": {"anomalous_hours": 2, "hours": 120},
        "defrost_hours": 3,
    }  # fmt: skip
    words = body["in_words"]["excluded_from_learning"]
    assert words == (
        f"excluded from learning: the last update ({iso(FIT_UNTIL + 5 * HOUR_S)}) left out "
        "1 hour of its window as COP anomalies (far less heat delivered than COP × heat-pump "
        "power); the first fit left out 2 of 120 hours as anomalies; 3 hours with a defrost "
        "cycle in the learned history were never learned from"
    )


def test_params_without_learning_say_nothing_was_left_out(
    client: TestClient, app: FastAPI, building: dict[str, Any], operator_key: str
) -> None:
    _add(app, 1)  # set by an operator: no fit, no runs, no learned_until
    body = client.get(URL, headers=auth(operator_key)).json()
    assert body["excluded_hours"] == {
        "last_update": None, "initial_fit": None, "defrost_hours": None,
    }  # fmt: skip
    assert body["in_words"]["excluded_from_learning"] == "no hours excluded from learning yet"
