"""POST/GET /v1/buildings: defaults, validation naming the field, impossible physics."""

from __future__ import annotations

from typing import Any

import pytest
from starlette.testclient import TestClient

from tests.helpers.api import BUILDING, auth


def _fields(response: Any) -> set[str]:
    assert response.headers["content-type"].startswith("application/problem+json")
    body = response.json()
    assert {"type", "title", "status", "detail"} <= body.keys()
    return {e["field"] for e in body.get("errors", [])}


def test_create_with_defaults_list_and_read(client: TestClient, operator_key: str) -> None:
    response = client.post("/v1/buildings", json=BUILDING, headers=auth(operator_key))
    assert response.status_code == 201
    assert response.headers["location"] == "/v1/buildings/house-1"
    body = response.json()
    assert body["comfort_schedule_c"] == [18.0] * 6 + [21.0] * 16 + [18.0] * 2
    assert body["calibration_mode"] == "online"
    assert (body["w_c_usd_per_degc_h"], body["w_e_usd_per_kwh"], body["w_d_usd_per_kw"]) == (
        0.2,
        0.15,
        0.8,
    )
    assert body["calibration_needed"] is True and body["learned_until"] is None
    listed = client.get("/v1/buildings", headers=auth(operator_key)).json()
    assert [b["id"] for b in listed] == ["house-1"]
    one = client.get("/v1/buildings/house-1", headers=auth(operator_key))
    assert one.status_code == 200 and one.json() == body
    missing = client.get("/v1/buildings/nope", headers=auth(operator_key))
    assert missing.status_code == 404
    again = client.post("/v1/buildings", json=BUILDING, headers=auth(operator_key))
    assert again.status_code == 409
    # No initial θ_state, no parameters yet.
    assert client.get("/v1/buildings/house-1/params", headers=auth(operator_key)).status_code == 404


def test_initial_theta_creates_version_one(client: TestClient, operator_key: str) -> None:
    theta = {"C": 4.0, "R_m": 1.5, "R_out": 9.0, "T_m": 19.0, "eta": 0.97, "alpha": 2.0}
    body = {
        **BUILDING,
        "theta_state": theta,
        "calibration_mode": "initial",
        "w_c_usd_per_degc_h": 1,
    }
    assert client.post("/v1/buildings", json=body, headers=auth(operator_key)).status_code == 201
    params = client.get("/v1/buildings/house-1/params", headers=auth(operator_key)).json()
    assert params["version"] == 1
    assert params["theta_state"]["C"] == {"value": 4.0, "unit": "kWh/°C", "bounds": [0.3, 60.0]}


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"timezone": "Mars/Olympus"}, "timezone"),
        ({"timezone": "not a zone"}, "timezone"),
        ({"p_hp_max_kw": 0}, "p_hp_max_kw"),
        ({"p_bh_max_kw": -1}, "p_bh_max_kw"),
        ({"comfort_schedule_c": [21.0] * 23}, "comfort_schedule_c"),
        ({"comfort_schedule_c": [21.0] * 23 + [80.0]}, "comfort_schedule_c[23]"),
        ({"calibration_mode": "sometimes"}, "calibration_mode"),
        ({"w_c_usd_per_degc_h": 0}, "w_c_usd_per_degc_h"),
        ({"w_e_usd_per_kwh": -0.1}, "w_e_usd_per_kwh"),
        ({"id": "bad id!"}, "id"),
        ({"name": ""}, "name"),
        ({"unknown": 1}, "unknown"),
        ({"theta_state": {"C": 4.0}}, "theta_state.R_m"),
        (
            {"theta_state": {"C": 4, "R_m": 1, "R_out": 9, "T_m": 19, "eta": -0.2, "alpha": 2}},
            "theta_state.eta",
        ),
        (
            {"theta_state": {"C": 5000, "R_m": 1, "R_out": 9, "T_m": 19, "eta": 0.9, "alpha": 2}},
            "theta_state.C",
        ),
        ({"forecast_provider": "open-meteo"}, "body"),
    ],
)
def test_bad_building_is_422_naming_the_field_and_stores_nothing(
    client: TestClient, operator_key: str, change: dict[str, Any], field: str
) -> None:
    response = client.post("/v1/buildings", json={**BUILDING, **change}, headers=auth(operator_key))
    assert response.status_code == 422, response.text
    assert field in _fields(response)
    assert client.get("/v1/buildings", headers=auth(operator_key)).json() == []


def test_malformed_json_body_is_a_problem(client: TestClient, operator_key: str) -> None:
    headers = {**auth(operator_key), "content-type": "application/json"}
    response = client.post("/v1/buildings", content=b"{not json", headers=headers)
    assert response.status_code == 422
    assert response.headers["content-type"].startswith("application/problem+json")


def test_scoped_operator_sees_only_its_building(
    client: TestClient, operator_key: str, make_key: Any
) -> None:
    for bid in ("a", "b"):
        body = {**BUILDING, "id": bid}
        assert (
            client.post("/v1/buildings", json=body, headers=auth(operator_key)).status_code == 201
        )
    scoped = make_key("operator", "a")
    assert [b["id"] for b in client.get("/v1/buildings", headers=auth(scoped)).json()] == ["a"]
    assert client.get("/v1/buildings/b", headers=auth(scoped)).status_code == 403
    created = client.post("/v1/buildings", json={**BUILDING, "id": "c"}, headers=auth(scoped))
    assert created.status_code == 403
