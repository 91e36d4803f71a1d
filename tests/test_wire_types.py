"""Numbers on the wire are JSON numbers and finite; temperatures are °C.

A string ("21"), a boolean or NaN/±Infinity where a number belongs is refused with a
problem document naming the field and the rule, for every home setting, the building
settings, prices, holds, away periods and forecasts, and nothing is stored (telemetry
refuses the body for a wrong type and rejects a non-finite row, its per-row design). An
outdoor temperature that only makes sense in °F is rejected with a message saying so.
"""

from __future__ import annotations

import json
from datetime import UTC, datetime
from typing import Any

import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.units import HOUR_S
from tests.helpers.api import BUILDING
from tests.helpers.bad_input import (
    COLS,
    FC,
    T0,
    TEL,
    B,
    assert_all_rows_rejected,
    assert_problem,
    post_raw,
    sample,
    snapshot,
)

BAD_NUMBERS: tuple[Any, ...] = ("21", True, float("nan"), float("inf"))
SETTINGS = {"power_cap_kw": 5.0, "bh_lockout_above_c": 5.0, "hp_lockout_below_c": -10.0,
            "hp_min_kw": 0.5, "comfort_band_c": 1.0}  # fmt: skip


def iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat()


def send_raw(client: TestClient, method: str, url: str, body: Any, headers: Any) -> Any:
    """Send JSON text that may hold NaN and ±Infinity (``json=`` cannot send them)."""
    raw = json.dumps(body, allow_nan=True)
    headers = {**headers, "content-type": "application/json"}
    return client.request(method, url, content=raw, headers=headers)


def assert_number_rule(response: Any, field: str, value: Any) -> None:
    problem = assert_problem(response, 422, field)
    rule = next(e["rule"] for e in problem["errors"] if e["field"] == field)
    want = "finite number" if isinstance(value, float) else "valid number"
    assert want in rule, (field, value, rule)


def test_building_settings_take_numbers_only(
    client: TestClient, app: FastAPI, seeded_keys: Any
) -> None:
    before = snapshot(app)
    for field in SETTINGS:
        for value in BAD_NUMBERS:
            r = send_raw(client, "PATCH", B, {field: value}, seeded_keys["operator"])
            assert_number_rule(r, field, value)
            new = {**BUILDING, "id": "house-2", field: value}
            assert_number_rule(post_raw(client, "/v1/buildings", new, seeded_keys["operator"]),
                               field, value)  # fmt: skip
    assert snapshot(app) == before
    # JSON numbers, integers included, are taken.
    r = client.patch(B, json={**SETTINGS, "power_cap_kw": 5}, headers=seeded_keys["operator"])
    assert r.status_code == 200, r.text
    assert r.json()["power_cap_kw"] == 5.0


def test_prices_holds_and_away_take_numbers_only(
    client: TestClient, app: FastAPI, seeded_keys: Any
) -> None:
    before = snapshot(app)
    start = (T0 // HOUR_S + 40) * HOUR_S
    for value in BAD_NUMBERS:
        body = {"hours": [{"ts": iso(start), "usd_per_kwh": value}]}
        r = post_raw(client, f"{B}/prices", body, seeded_keys["homeowner"])
        assert_number_rule(r, "hours[0].usd_per_kwh", value)
        r = post_raw(client, f"{B}/hold", {"setpoint_c": value}, seeded_keys["homeowner"])
        assert_number_rule(r, "setpoint_c", value)
        away = {"start": iso(start), "end": iso(start + 24 * HOUR_S), "setpoint_c": value}
        r = post_raw(client, f"{B}/away", away, seeded_keys["homeowner"])
        assert_number_rule(r, "setpoint_c", value)
        hours = [{"ts": iso(start), "t_out_c": value, "q_sol_wm2": 0.0}]
        assert_number_rule(post_raw(client, FC, {"hours": hours}, seeded_keys["gateway"]),
                           "hours[0].t_out_c", value)  # fmt: skip
    assert snapshot(app) == before


@pytest.mark.parametrize("value", ["3.0", True, None, [3.0]])
def test_telemetry_refuses_a_body_with_a_non_number(
    client: TestClient, app: FastAPI, seeded_keys: Any, value: Any
) -> None:
    before = snapshot(app)
    r = client.post(TEL, json={"samples": [sample(40), sample(41, t_out_c=value)]},
                    headers=seeded_keys["gateway"])  # fmt: skip
    problem = assert_problem(r, 422, "samples[1].t_out_c")
    assert problem["errors"][0]["rule"] in ("must be a number", "required")
    assert snapshot(app) == before


def test_outdoor_fahrenheit_is_named_in_telemetry_and_forecasts(
    client: TestClient, app: FastAPI, seeded_keys: Any
) -> None:
    before = snapshot(app)
    out = client.post(
        TEL, json={"samples": [sample(40, t_out_c=77.0), sample(41, t_out_c=51.8)]},
        headers=seeded_keys["gateway"],
    )  # fmt: skip
    assert_all_rows_rejected(
        out,
        [
            ("samples[0].t_out_c", "77 is above 50 °C: it looks like °F (77 °F = 25.0 °C)"),
            ("samples[1].t_out_c", "looks like °F (51.8 °F = 11.0 °C)"),
        ],
    )
    csv_body = ",".join(COLS) + "\n" + f"{iso(T0 + 300 * 40)},20.5,95,0,1,0\n"
    out = client.post(
        TEL, content=csv_body, headers={**seeded_keys["gateway"], "content-type": "text/csv"}
    )
    assert_all_rows_rejected(out, [("samples[0].t_out_c", "95 °F = 35.0 °C")])
    out = client.post(TEL, json={"samples": [sample(40, t_out_c=140.0)]},
                      headers=seeded_keys["gateway"])  # fmt: skip
    assert_all_rows_rejected(out, [("samples[0].t_out_c", "must lie in [-60, 50] °C")])
    hours = [{"ts": iso((T0 // HOUR_S + 40) * HOUR_S), "t_out_c": 86.0, "q_sol_wm2": 0.0}]
    problem = assert_problem(client.post(FC, json={"hours": hours}, headers=seeded_keys["gateway"]),
                             422, "hours[0].t_out_c")  # fmt: skip
    assert "looks like °F (86 °F = 30.0 °C)" in problem["errors"][0]["rule"]
    assert snapshot(app) == before
    # The top of the °C range, and a hot day, are readings.
    ok = client.post(TEL, json={"samples": [sample(40, t_out_c=50.0), sample(41, t_out_c=38.0)]},
                     headers=seeded_keys["gateway"])  # fmt: skip
    assert ok.json()["accepted"] == 2
