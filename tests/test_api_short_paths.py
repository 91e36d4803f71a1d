"""With exactly one building, /action, /params, /discomfort-price, /telemetry serve it."""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any

from starlette.testclient import TestClient

from tests.helpers.api import BUILDING, auth


def test_short_paths_serve_the_only_building(
    client: TestClient, operator_key: str, make_key: Any
) -> None:
    op = auth(operator_key)
    none = client.get("/action", headers=op)
    assert none.status_code == 404 and "it has 0" in none.json()["detail"]
    theta = {"C": 5.0, "R_m": 1.0, "R_out": 8.0, "T_m": 20.0, "eta": 0.95, "alpha": 3.0}
    client.post("/v1/buildings", json={**BUILDING, "theta_state": theta}, headers=op)
    gw, home = auth(make_key("gateway", "house-1")), auth(make_key("homeowner", "house-1"))
    ts = datetime.fromtimestamp((int(time.time()) // 3600 - 1) * 3600, UTC).isoformat()
    sample = {"ts": ts, "t_in_c": 20, "t_out_c": 1, "q_sol_wm2": 0, "p_hp_kw": 1, "p_bh_kw": 0}
    assert client.post("/telemetry", json={"samples": [sample]}, headers=gw).json()["accepted"] == 1
    long = client.get("/v1/buildings/house-1/telemetry", headers=op).json()
    assert long["count"] == 1 and client.get("/telemetry", headers=op).json() == long
    assert (
        client.put("/discomfort-price", json={"w_c_usd_per_degc_h": 0.7}, headers=home).status_code
        == 200
    )
    assert (
        client.get("/v1/buildings/house-1/discomfort-price", headers=home).json()[
            "w_c_usd_per_degc_h"
        ]
        == 0.7
    )
    assert (
        client.get("/params", headers=op).json()
        == client.get("/v1/buildings/house-1/params", headers=op).json()
    )
    short, full = (
        client.get("/action", headers=gw),
        client.get("/v1/buildings/house-1/action", headers=gw),
    )
    assert short.json() == full.json() and short.headers["etag"] == full.headers["etag"]
