"""Bad input, one test per class: each is refused with a reason naming the field, and the
stored data (every table, counted before and after) is left as it was.

Telemetry keeps its documented per-row design: a body that parses is answered 200 and
each implausible row is rejected with its field and reason while the good rows are
stored, so a body whose rows are all bad is 200 with ``accepted: 0`` and every row in
``rejections`` (a gateway's batch of one bad sample is not an error of the request).
Malformed bodies, wrong media types, oversized bodies and every other endpoint's bad
input are 4xx problem documents (``application/problem+json``) naming the field.
Complements tests/test_api_telemetry.py, which checks mixed bodies field by field.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient

from controller.units import HOUR_S
from service.api.app import create_app
from service.core.settings import Settings
from tests.helpers.api import BUILDING
from tests.helpers.bad_input import (
    COLS,
    FC,
    PRICE,
    T0,
    TEL,
    B,
    assert_all_rows_rejected,
    assert_problem,
    iso,
    post_raw,
    sample,
    snapshot,
)


def test_non_finite_numbers(client: TestClient, app: FastAPI, seeded_keys: Any) -> None:
    before = snapshot(app)
    bad = [
        sample(30, t_in_c=float("nan")),
        sample(31, t_out_c=float("inf")),
        sample(32, q_sol_wm2=float("-inf")),
        sample(33, p_hp_kw=float("nan")),
        sample(34, p_bh_kw=float("inf")),
    ]
    out = post_raw(client, TEL, {"samples": bad}, seeded_keys["gateway"])
    names = ["t_in_c", "t_out_c", "q_sol_wm2", "p_hp_kw", "p_bh_kw"]
    assert_all_rows_rejected(out, [(f"samples[{i}].{n}", "finite") for i, n in enumerate(names)])
    csv_body = ",".join(COLS) + "\n" + f"{iso(T0 + 300 * 40)},nan,1,0,1,0\n"
    out = client.post(
        TEL, content=csv_body, headers={**seeded_keys["gateway"], "content-type": "text/csv"}
    )
    assert_all_rows_rejected(out, [("samples[0].t_in_c", "finite")])
    fc = {"hours": [{"ts": iso(T0 + 8 * HOUR_S), "t_out_c": float("nan"), "q_sol_wm2": 0.0}]}
    assert_problem(post_raw(client, FC, fc, seeded_keys["gateway"]), 422, "hours[0].t_out_c")
    price = {"w_c_usd_per_degc_h": float("inf")}
    put = client.put(
        PRICE, content=json.dumps(price), headers={**seeded_keys["homeowner"],
                                                   "content-type": "application/json"},
    )  # fmt: skip
    assert_problem(put, 422, "w_c_usd_per_degc_h")
    new = {**BUILDING, "id": "house-2", "p_hp_max_kw": float("inf")}
    assert_problem(
        post_raw(client, "/v1/buildings", new, seeded_keys["operator"]), 422, "p_hp_max_kw"
    )
    assert snapshot(app) == before


def test_out_of_range_temperatures_and_powers(
    client: TestClient, app: FastAPI, seeded_keys: Any
) -> None:
    before = snapshot(app)
    bad = [
        sample(30, t_in_c=-30.5),
        sample(31, t_out_c=130.5),  # not outdoor air in °C nor in °F
        sample(32, t_out_c=-61.0),
        sample(33, q_sol_wm2=-1.0),
        sample(34, q_sol_wm2=1500.5),
        sample(35, p_hp_kw=-0.01),
        sample(36, p_bh_kw=-1.0),
        sample(37, t_in_c=120.0),  # not a room temperature in °C nor in °F
    ]
    fields = ["t_in_c", "t_out_c", "t_out_c", "q_sol_wm2", "q_sol_wm2", "p_hp_kw", "p_bh_kw",
              "t_in_c"]  # fmt: skip
    out = client.post(TEL, json={"samples": bad}, headers=seeded_keys["gateway"])
    assert_all_rows_rejected(
        out, [(f"samples[{i}].{f}", "must lie in") for i, f in enumerate(fields)]
    )
    fc = {"hours": [{"ts": iso(T0 + 8 * HOUR_S), "t_out_c": 61.0, "q_sol_wm2": 1600.0}]}
    assert_problem(
        client.post(FC, json=fc, headers=seeded_keys["gateway"]), 422,
        "hours[0].t_out_c", "hours[0].q_sol_wm2",
    )  # fmt: skip
    for field, value in (("p_hp_max_kw", 0), ("p_hp_max_kw", 1001), ("p_bh_max_kw", -1)):
        new = {**BUILDING, "id": "house-2", field: value}
        response = client.post("/v1/buildings", json=new, headers=seeded_keys["operator"])
        assert_problem(response, 422, field)
    schedule = {**BUILDING, "id": "house-2", "comfort_schedule_c": [21.0] * 23 + [40.0]}
    response = client.post("/v1/buildings", json=schedule, headers=seeded_keys["operator"])
    assert_problem(response, 422, "comfort_schedule_c[23]")
    assert snapshot(app) == before


def test_power_above_the_buildings_limits(
    client: TestClient, app: FastAPI, seeded_keys: Any
) -> None:
    before = snapshot(app)
    bad = [sample(30, p_hp_kw=3.001), sample(31, p_bh_kw=6.5), sample(32, p_hp_kw=40.0)]
    out = client.post(TEL, json={"samples": bad}, headers=seeded_keys["gateway"])
    assert_all_rows_rejected(
        out,
        [
            ("samples[0].p_hp_kw", "above the building's limit of 3 kW"),
            ("samples[1].p_bh_kw", "above the building's limit of 6 kW"),
            ("samples[2].p_hp_kw", "above the building's limit of 3 kW"),
        ],
    )
    assert snapshot(app) == before
    # Exactly at the limits is a full-power hour, not an error.
    at_limit = client.post(
        TEL,
        json={"samples": [sample(30, p_hp_kw=3.0, p_bh_kw=6.0)]},
        headers=seeded_keys["gateway"],
    )
    assert at_limit.json()["accepted"] == 1


def test_indoor_temperature_in_fahrenheit_is_named(
    client: TestClient, app: FastAPI, seeded_keys: Any
) -> None:
    before = snapshot(app)
    out = client.post(
        TEL, json={"samples": [sample(30, t_in_c=69.8), sample(31, t_in_c=50.0)]},
        headers=seeded_keys["gateway"],
    )  # fmt: skip
    assert_all_rows_rejected(
        out,
        [
            ("samples[0].t_in_c", "looks like °F (69.8 °F = 21.0 °C); send °C"),
            ("samples[1].t_in_c", "looks like °F (50 °F = 10.0 °C)"),
        ],
    )
    csv_body = ",".join(COLS) + "\n" + f"{iso(T0 + 300 * 40)},71.6,35.6,0,1,0\n"
    out = client.post(
        TEL, content=csv_body, headers={**seeded_keys["gateway"], "content-type": "text/csv"}
    )
    assert_all_rows_rejected(out, [("samples[0].t_in_c", "71.6 °F = 22.0 °C")])
    assert snapshot(app) == before
    ok = client.post(
        TEL, json={"samples": [sample(30, t_in_c=45.0)]}, headers=seeded_keys["gateway"]
    )
    assert ok.json()["accepted"] == 1  # the top of the °C range is still a reading


def test_timestamps_without_an_offset_or_not_iso(
    client: TestClient, app: FastAPI, seeded_keys: Any
) -> None:
    before = snapshot(app)
    naive = "2024-01-15T06:00:00"
    rows = {"samples": [sample(30), sample(31, ts=naive)]}
    assert_problem(
        client.post(TEL, json=rows, headers=seeded_keys["gateway"]), 422, "samples[1].ts"
    )
    fc: dict[str, Any] = {"hours": [{"ts": naive, "t_out_c": 1.0, "q_sol_wm2": 0.0}]}
    assert_problem(client.post(FC, json=fc, headers=seeded_keys["gateway"]), 422, "hours[0].ts")
    fc = {"issued_at": naive, "hours": [{"ts": iso(T0), "t_out_c": 1.0, "q_sol_wm2": 0.0}]}
    assert_problem(client.post(FC, json=fc, headers=seeded_keys["gateway"]), 422, "issued_at")
    # Epoch numbers are not ISO 8601 (they used to be read as seconds or milliseconds).
    for at in (naive, "1705298400", "1705298400000", "yesterday"):
        response = client.get(f"{B}/action", params={"at": at}, headers=seeded_keys["gateway"])
        assert_problem(response, 422, "at")
    fc = {"hours": [{"ts": T0, "t_out_c": 1.0, "q_sol_wm2": 0.0}]}
    assert_problem(client.post(FC, json=fc, headers=seeded_keys["gateway"]), 422, "hours[0].ts")
    cycle = client.post(f"{B}/cycle", json={"at": 1705298400}, headers=seeded_keys["operator"])
    assert_problem(cycle, 422, "at")
    assert snapshot(app) == before


def test_timestamps_too_far_in_the_future_or_past(
    client: TestClient, app: FastAPI, seeded_keys: Any
) -> None:
    before = snapshot(app)
    tolerance = Settings().future_tolerance_s
    rows = [
        sample(0, ts=iso(int(time.time()) + tolerance + 120)),
        sample(0, ts="2099-12-31T23:55:00Z"),
        sample(0, ts="1969-12-31T23:55:00Z"),
    ]
    out = client.post(TEL, json={"samples": rows}, headers=seeded_keys["gateway"])
    assert_all_rows_rejected(
        out,
        [
            ("samples[0].ts", "tolerance in the future"),
            ("samples[1].ts", "tolerance in the future"),
            ("samples[2].ts", "before 1970"),
        ],
    )
    # Instants beyond the years the API serves are refused, not a 500 (they overflowed
    # the calendar arithmetic of the fallback plan).
    for path in (f"{B}/action", f"{B}/forecast", "/action"):
        for at in ("9999-12-31T23:00:00Z", "0001-01-01T00:00:00+05:00", "2100-01-01T00:00:00Z"):
            response = client.get(path, params={"at": at}, headers=seeded_keys["gateway"])
            assert_problem(response, 422, "at")
    fc = {"hours": [{"ts": "2100-01-01T00:00:00Z", "t_out_c": 1.0, "q_sol_wm2": 0.0}]}
    assert_problem(client.post(FC, json=fc, headers=seeded_keys["gateway"]), 422, "hours[0].ts")
    cycle = client.post(
        f"{B}/cycle", json={"at": "9999-12-31T23:59:59Z"}, headers=seeded_keys["operator"]
    )
    assert_problem(cycle, 422, "at")
    assert snapshot(app) == before


def test_duplicates_with_different_values(
    client: TestClient, app: FastAPI, seeded_keys: Any
) -> None:
    before = snapshot(app)
    # Every row of this body contradicts a stored sample, or an earlier row of the body.
    body = {"samples": [sample(0, t_in_c=25.0), sample(1, p_hp_kw=2.5)]}
    out = client.post(TEL, json=body, headers=seeded_keys["gateway"])
    assert_all_rows_rejected(out, [("samples[0]", "conflict"), ("samples[1]", "conflict")])
    exported = client.get(TEL, headers=seeded_keys["operator"], params={"limit": 2}).json()[
        "samples"
    ]
    assert [s["t_in_c"] for s in exported] == [20.5, 20.5]
    assert [s["p_hp_kw"] for s in exported] == [1.2, 1.2]
    same_hour = [{"ts": iso(T0 + 9 * HOUR_S), "t_out_c": t, "q_sol_wm2": 0.0} for t in (1.0, 4.0)]
    response = client.post(FC, json={"hours": same_hour}, headers=seeded_keys["gateway"])
    problem = assert_problem(response, 422, "hours")
    assert "hours[1].ts is the same hour as hours[0].ts" in problem["errors"][0]["rule"]
    taken = client.post("/v1/buildings", json=BUILDING, headers=seeded_keys["operator"])
    assert_problem(taken, 409)
    assert snapshot(app) == before


@pytest.fixture
def small_app(db_url: str) -> Iterator[tuple[TestClient, FastAPI]]:
    """An app whose body limit is 2 KiB."""
    application = create_app(Settings(database_url=db_url, max_body_bytes=2048))
    with TestClient(application) as c:
        yield c, application
    application.state.engine.dispose()


def test_oversized_bodies_declared_or_streamed(
    small_app: tuple[TestClient, FastAPI], seeded_keys: Any
) -> None:
    client, app = small_app
    before = snapshot(app)
    hours = [{"ts": iso(T0 + k * HOUR_S), "t_out_c": 1.0, "q_sol_wm2": 0.0} for k in range(60)]
    fc = json.dumps({"hours": hours}).encode()
    new = json.dumps({**BUILDING, "id": "house-2", "name": "x" * 3000}).encode()
    price = json.dumps({"w_c_usd_per_degc_h": 0.4, "pad": " " * 3000}).encode()
    cases = [("POST", FC, fc, "gateway"), ("POST", "/v1/buildings", new, "operator"),
             ("PUT", PRICE, price, "homeowner")]  # fmt: skip
    for method, url, body, role in cases:
        assert len(body) > 2048
        headers = {**seeded_keys[role], "content-type": "application/json"}
        declared = client.request(method, url, content=body, headers=headers)
        assert_problem(declared, 413)

        def chunks(data: bytes = body) -> Iterator[bytes]:
            for i in range(0, len(data), 500):
                yield data[i : i + 500]

        # Chunked, with no Content-Length: refused as the body passes the limit.
        streamed = client.request(method, url, content=chunks(), headers=headers)
        assert_problem(streamed, 413)
    assert snapshot(app) == before


def test_wrong_content_type(client: TestClient, app: FastAPI, seeded_keys: Any) -> None:
    before = snapshot(app)
    good_fc = json.dumps(
        {"hours": [{"ts": iso(T0 + 9 * HOUR_S), "t_out_c": 1.0, "q_sol_wm2": 0.0}]}
    )
    good_tel = json.dumps({"samples": [sample(30)]})
    cases = [
        ("POST", TEL, good_tel, "text/plain", "gateway"),
        ("POST", TEL, good_tel, "application/x-www-form-urlencoded", "gateway"),
        ("POST", TEL, good_tel, None, "gateway"),
        ("POST", FC, good_fc, "text/plain", "gateway"),
        ("POST", FC, good_fc, "text/csv", "gateway"),
        ("POST", FC, good_fc, None, "gateway"),
        ("PUT", PRICE, '{"w_c_usd_per_degc_h": 0.4}', "text/plain", "homeowner"),
        ("POST", "/v1/buildings", json.dumps({**BUILDING, "id": "h2"}), "text/xml", "operator"),
        ("POST", f"{B}/cycle", "{}", "text/plain", "operator"),
    ]
    for method, url, body, media, role in cases:
        headers = dict(seeded_keys[role])
        if media:
            headers["content-type"] = media
        response = client.request(method, url, content=body, headers=headers)
        assert_problem(response, 415)
    assert snapshot(app) == before
    # A charset parameter is still JSON.
    ok = client.post(
        FC,
        content=good_fc,
        headers={**seeded_keys["gateway"], "content-type": "application/json; charset=utf-8"},
    )
    assert ok.status_code == 200


def test_unknown_or_malformed_building(client: TestClient, app: FastAPI, seeded_keys: Any) -> None:
    before = snapshot(app)
    op = seeded_keys["operator"]
    ghost = "/v1/buildings/ghost"
    calls = [
        ("GET", ghost, None), ("GET", f"{ghost}/action", None), ("GET", f"{ghost}/telemetry", None),
        ("POST", f"{ghost}/telemetry", {"samples": [sample(30)]}),
        ("POST", f"{ghost}/forecast", {"hours": [{"ts": iso(T0), "t_out_c": 1, "q_sol_wm2": 0}]}),
        ("PUT", f"{ghost}/discomfort-price", {"w_c_usd_per_degc_h": 0.5}),
        ("GET", f"{ghost}/params", None), ("POST", f"{ghost}/cycle", None),
        ("GET", "/v1/dashboard/buildings/ghost/kpis", None),
    ]  # fmt: skip
    for method, url, body in calls:
        problem = assert_problem(client.request(method, url, json=body, headers=op), 404)
        assert "ghost" in problem["detail"]
    for bad_id in ("bad id!", "-leading-dash", "x" * 65):
        response = client.get(f"/v1/buildings/{bad_id}/action", headers=op)
        assert_problem(response, 422, "building_id")
    assert snapshot(app) == before


def test_w_c_outside_its_bounds(client: TestClient, app: FastAPI, seeded_keys: Any) -> None:
    before = snapshot(app)
    for path in (PRICE, "/discomfort-price"):  # the short path serves the only building
        for value in (0, -0.1, 100.0001, 1e308, "0.5", None, True):
            body = {"w_c_usd_per_degc_h": value}
            response = client.put(path, json=body, headers=seeded_keys["homeowner"])
            assert_problem(response, 422, "w_c_usd_per_degc_h")
    new = {**BUILDING, "id": "house-2", "w_c_usd_per_degc_h": 0}
    assert_problem(client.post("/v1/buildings", json=new, headers=seeded_keys["operator"]), 422,
                   "w_c_usd_per_degc_h")  # fmt: skip
    after = snapshot(app)
    assert after == before  # no new audit entry, no recalibration flag, same w_c


def test_malformed_csv(client: TestClient, app: FastAPI, seeded_keys: Any) -> None:
    before = snapshot(app)
    header = ",".join(COLS)
    good = f"{iso(T0 + 300 * 40)},20.5,3,0,1,0"
    cases: list[tuple[bytes, str]] = [
        # A spreadsheet's European export: semicolons and decimal commas.
        (f"{header.replace(',', ';')}\n{good.replace(',', ';')}\n".encode(), "header.ts"),
        (f"{header}\n{good}\n{iso(T0 + 300 * 41)},20.5,3,,1,0\n".encode(), "samples[1].q_sol_wm2"),
        (f"{header}\n{good}\n{iso(T0 + 300 * 41)},20.5,3,0,1\n".encode(), "samples[1]"),
        (f"{header}\n{good}\n".encode("utf-16"), "body"),
        (f"{header}\n\xff{good}\n".encode("latin-1"), "body"),
        (f"{header}\n{good}\n{iso(T0 + 300 * 41)},20.5,3,0,1,0,extra\n".encode(), "samples[1]"),
        (f"{header}\n2024-13-01T00:00:00Z,20.5,3,0,1,0\n".encode(), "samples[0].ts"),
        (f'{header}\n{good}\n{iso(T0 + 300 * 41)},"20,5",3,0,1,0\n'.encode(), "samples[1].t_in_c"),
        (b"", "header.ts"),
    ]
    for body, field in cases:
        response = client.post(
            TEL, content=body, headers={**seeded_keys["gateway"], "content-type": "text/csv"}
        )
        assert_problem(response, 422, field)
    assert snapshot(app) == before
    # A header without rows is an empty, valid upload.
    empty = client.post(
        TEL, content=header + "\n", headers={**seeded_keys["gateway"], "content-type": "text/csv"}
    )
    assert empty.json() == {"accepted": 0, "duplicates": 0, "rejected": 0, "rejections": []}
