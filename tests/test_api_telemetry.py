"""POST/GET …/telemetry: JSON and CSV, idempotence, conflicts, per-row rejection, malformed
bodies, size and media-type limits, paged export in both resolutions."""

from __future__ import annotations

import math
import time
from datetime import UTC, datetime
from typing import Any

import pytest
from starlette.testclient import TestClient

from controller.units import HOUR_S
from service.api.app import create_app
from service.core.settings import Settings
from tests.helpers.api import auth

T0 = (int(time.time()) // HOUR_S - 48) * HOUR_S  # two days ago, on the hour
URL = "/v1/buildings/house-1/telemetry"
COLS = ["ts", "t_in_c", "t_out_c", "q_sol_wm2", "p_hp_kw", "p_bh_kw"]


def iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat()


def sample(k: int, **over: Any) -> dict[str, Any]:
    s = {"ts": iso(T0 + 300 * k), "t_in_c": 20.0 + k / 10, "t_out_c": 2.0, "q_sol_wm2": 10.0 * k,
         "p_hp_kw": 1.5, "p_bh_kw": 0.0}  # fmt: skip
    s.update(over)
    return s


def csv_body(samples: list[dict[str, Any]], extra: str = "") -> str:
    lines = [",".join(COLS) + extra]
    lines += [",".join(str(s[c]) for c in COLS) for s in samples]
    return "\n".join(lines) + "\n"


@pytest.fixture
def gw(make_key: Any, building: dict[str, Any]) -> dict[str, str]:
    return auth(make_key("gateway", "house-1"))


@pytest.fixture
def op(operator_key: str) -> dict[str, str]:
    return auth(operator_key)


def stored(client: TestClient, op: dict[str, str]) -> list[dict[str, Any]]:
    return client.get(URL, headers=op, params={"limit": 50000}).json()["samples"]


def test_json_post_then_identical_resend_is_all_duplicates(
    client: TestClient, gw: dict[str, str], op: dict[str, str]
) -> None:
    body = {"samples": [sample(k) for k in range(12)]}
    first = client.post(URL, json=body, headers=gw)
    assert first.status_code == 200, first.text
    assert first.json() == {"accepted": 12, "duplicates": 0, "rejected": 0, "rejections": []}
    again = client.post(URL, json=body, headers=gw).json()
    assert (again["accepted"], again["duplicates"], again["rejected"]) == (0, 12, 0)
    rows = stored(client, op)
    assert len(rows) == 12
    assert rows[3]["t_in_c"] == 20.3 and rows[3]["defrost"] is False
    assert rows[0]["ts"] == iso(T0).replace("+00:00", "Z")


def test_csv_post_equals_json_and_offsets_are_honoured(
    client: TestClient, gw: dict[str, str], op: dict[str, str]
) -> None:
    samples = [sample(k) for k in range(6)]
    # The same instant written with a +02:00 offset is the same sample.
    moved = datetime.fromtimestamp(T0, UTC).astimezone().isoformat()
    samples[0]["ts"] = moved
    headers = {**gw, "content-type": "text/csv; charset=utf-8"}
    response = client.post(URL, content=csv_body(samples), headers=headers)
    assert response.json()["accepted"] == 6
    dup = client.post(URL, json={"samples": [sample(0)]}, headers=gw).json()
    assert dup["duplicates"] == 1


def test_changed_resend_is_a_conflict_per_row(
    client: TestClient, gw: dict[str, str], op: dict[str, str]
) -> None:
    client.post(URL, json={"samples": [sample(0), sample(1)]}, headers=gw)
    body = {"samples": [sample(0, t_in_c=25.0), sample(1), sample(2), sample(2, p_hp_kw=2.0)]}
    out = client.post(URL, json=body, headers=gw).json()
    assert (out["accepted"], out["duplicates"], out["rejected"]) == (1, 1, 2)
    assert [r["index"] for r in out["rejections"]] == [0, 3]
    assert all("conflict" in r["reason"] for r in out["rejections"])
    rows = stored(client, op)
    assert [r["t_in_c"] for r in rows] == [20.0, 20.1, 20.2]


@pytest.mark.parametrize(
    ("bad", "field"),
    [
        ({"t_in_c": math.nan}, "t_in_c"),
        ({"t_out_c": math.inf}, "t_out_c"),
        ({"t_in_c": 61.0}, "t_in_c"),
        ({"t_in_c": -31.0}, "t_in_c"),
        ({"t_out_c": -61.0}, "t_out_c"),
        ({"q_sol_wm2": 1501.0}, "q_sol_wm2"),
        ({"q_sol_wm2": -1.0}, "q_sol_wm2"),
        ({"p_hp_kw": -0.1}, "p_hp_kw"),
        ({"p_hp_kw": 3.5}, "p_hp_kw"),  # building limit 3 kW
        ({"p_bh_kw": 6.5}, "p_bh_kw"),  # building limit 6 kW
        ({"ts": iso(int(time.time()) + 3600)}, "ts"),  # an hour in the future
    ],
)
def test_implausible_rows_are_rejected_and_good_rows_stored(
    client: TestClient, gw: dict[str, str], op: dict[str, str], bad: dict[str, Any], field: str
) -> None:
    body = {"samples": [sample(0), sample(1, **bad), sample(2)]}
    # json= cannot carry NaN/Infinity; the gateway's JSON encoder may, so send raw text.
    import json

    raw = json.dumps(body, allow_nan=True)
    out = client.post(URL, content=raw, headers={**gw, "content-type": "application/json"})
    assert out.status_code == 200, out.text
    res = out.json()
    assert (res["accepted"], res["rejected"]) == (2, 1)
    assert res["rejections"][0]["index"] == 1
    assert res["rejections"][0]["field"] == f"samples[1].{field}"
    assert [r["ts"] for r in stored(client, op)] == [
        iso(T0).replace("+00:00", "Z"),
        iso(T0 + 600).replace("+00:00", "Z"),
    ]


def test_csv_non_finite_rows_are_rejected(client: TestClient, gw: dict[str, str]) -> None:
    samples = [sample(0), sample(1, t_in_c="nan"), sample(2, p_bh_kw="inf")]
    out = client.post(URL, content=csv_body(samples), headers={**gw, "content-type": "text/csv"})
    res = out.json()
    assert res["accepted"] == 1
    assert [(r["field"], r["reason"]) for r in res["rejections"]] == [
        ("samples[1].t_in_c", "must be finite"),
        ("samples[2].p_bh_kw", "must be finite"),
    ]


@pytest.mark.parametrize(
    ("content", "ctype", "field"),
    [
        ('{"samples": [' + '{"ts": "2024-01-01T00:00:00", "t_in_c": 20, "t_out_c": 1,'
         ' "q_sol_wm2": 0, "p_hp_kw": 1, "p_bh_kw": 0}]}', "application/json", "samples[0].ts"),
        ('{"samples": [{"ts": "2024-01-01T00:00:00Z", "t_out_c": 1, "q_sol_wm2": 0,'
         ' "p_hp_kw": 1, "p_bh_kw": 0}]}', "application/json", "samples[0].t_in_c"),
        ('{"samples": [{"ts": "2024-01-01T00:00:00Z", "t_in_c": "20", "t_out_c": 1,'
         ' "q_sol_wm2": 0, "p_hp_kw": 1, "p_bh_kw": 0}]}', "application/json", "samples[0].t_in_c"),
        ('{"samples": [{"ts": "yesterday", "t_in_c": 20, "t_out_c": 1, "q_sol_wm2": 0,'
         ' "p_hp_kw": 1, "p_bh_kw": 0, "defrost": "no"}]}', "application/json", "samples[0].ts"),
        ('{"samples": [1]}', "application/json", "samples[0]"),
        ('{"rows": []}', "application/json", "samples"),
        ("{oops", "application/json", "body"),
        ("ts,t_in_c\n2024-01-01T00:00:00Z,20\n", "text/csv", "header.t_out_c"),
        ("ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw\n2024-01-01T00:00:00Z,x,1,0,1,0\n",
         "text/csv", "samples[0].t_in_c"),
        ("ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw\n2024-01-01T00:00:00,20,1,0,1,0\n",
         "text/csv", "samples[0].ts"),
        ("ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw,defrost\n"
         "2024-01-01T00:00:00Z,20,1,0,1,0,maybe\n", "text/csv", "samples[0].defrost"),
        ("ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw\n2024-01-01T00:00:00Z,20,1\n",
         "text/csv", "samples[0]"),
    ],
)  # fmt: skip
def test_malformed_body_is_422_as_a_whole(
    client: TestClient, gw: dict[str, str], op: dict[str, str], content: str, ctype: str, field: str
) -> None:
    good = ",".join(str(sample(5)[c]) for c in COLS)
    if ctype == "text/csv" and content.startswith("ts,t_in_c,t_out_c"):
        content += good + "\n"  # a good row after the bad one is not stored either
    response = client.post(URL, content=content, headers={**gw, "content-type": ctype})
    assert response.status_code == 422, response.text
    assert response.headers["content-type"].startswith("application/problem+json")
    assert field in {e["field"] for e in response.json()["errors"]}
    assert stored(client, op) == []


def test_wrong_media_type_is_415(
    client: TestClient, gw: dict[str, str], op: dict[str, str]
) -> None:
    response = client.post(URL, content="x", headers={**gw, "content-type": "text/plain"})
    assert response.status_code == 415
    assert response.json()["status"] == 415
    assert stored(client, op) == []


def test_oversized_body_is_413_declared_or_streamed(
    db_url: str, make_key: Any, building: dict[str, Any]
) -> None:
    app = create_app(Settings(database_url=db_url, max_body_bytes=2048))
    gw = auth(make_key("gateway", "house-1"))
    body = csv_body([sample(k) for k in range(60)]).encode()
    assert len(body) > 2048
    with TestClient(app) as c:
        declared = c.post(URL, content=body, headers={**gw, "content-type": "text/csv"})
        assert declared.status_code == 413
        assert declared.headers["content-type"].startswith("application/problem+json")

        def chunks() -> Any:
            for i in range(0, len(body), 512):
                yield body[i : i + 512]

        streamed = c.post(URL, content=chunks(), headers={**gw, "content-type": "text/csv"})
        assert streamed.status_code == 413
        # sample(0) was in both refused bodies: accepted now means neither stored anything.
        small = c.post(
            URL, content=csv_body([sample(0)]), headers={**gw, "content-type": "text/csv"}
        )
        assert small.json()["accepted"] == 1
    app.state.engine.dispose()


def test_defrost_is_stored_and_flags_the_hour(
    client: TestClient, gw: dict[str, str], op: dict[str, str]
) -> None:
    samples = [sample(k, defrost=(k == 4)) for k in range(12)]
    client.post(URL, json={"samples": samples}, headers=gw)
    rows = stored(client, op)
    assert [r["defrost"] for r in rows].count(True) == 1
    hours = client.get(URL, headers=op, params={"resolution": "hourly"}).json()["hours"]
    assert hours[0]["defrost"] is True


def test_hourly_export_with_coverage_and_missing_hours(
    client: TestClient, gw: dict[str, str], op: dict[str, str]
) -> None:
    # Hour 0 full, hour 1 empty, hour 2 with 6 of 12 samples (below 75 %).
    samples = [sample(k) for k in range(12)] + [sample(24 + k) for k in range(6)]
    client.post(URL, json={"samples": samples}, headers=gw)
    params = {"resolution": "hourly", "from": iso(T0), "to": iso(T0 + 3 * HOUR_S)}
    hours = client.get(URL, headers=op, params=params).json()["hours"]
    assert [h["coverage"] for h in hours] == [1.0, 0.0, 0.5]
    assert [h["missing"] for h in hours] == [False, True, True]
    assert hours[0]["t_in_c"] == pytest.approx(sum(20.0 + k / 10 for k in range(12)) / 12)
    assert hours[0]["p_hp_kw"] == 1.5 and hours[2]["t_in_c"] is None
    text = client.get(URL, headers={**op, "accept": "text/csv"}, params=params).text
    lines = text.strip().splitlines()
    assert (
        lines[0] == "ts,t_in_c,t_out_c,q_sol_wm2,p_hp_kw,p_bh_kw,coverage,n_samples,missing,defrost"
    )
    assert len(lines) == 4 and lines[2].endswith(",,0.0,0,true,false")


def test_five_minute_export_pages_and_csv_round_trips(
    client: TestClient, gw: dict[str, str], op: dict[str, str]
) -> None:
    samples = [sample(k) for k in range(30)]
    client.post(URL, json={"samples": samples}, headers=gw)
    seen: list[str] = []
    page = client.get(URL, headers=op, params={"limit": 12}).json()
    pages = 1
    while True:
        seen += [s["ts"] for s in page["samples"]]
        if page["next"] is None:
            break
        page = client.get(page["next"], headers=op).json()
        pages += 1
    assert pages == 3 and len(seen) == 30 and len(set(seen)) == 30
    window = client.get(URL, headers=op, params={"from": iso(T0 + 600), "to": iso(T0 + 1500)})
    assert window.json()["count"] == 3
    csv_resp = client.get(URL, headers={**op, "accept": "text/csv"}, params={"limit": 10})
    assert csv_resp.headers["content-type"].startswith("text/csv")
    assert 'rel="next"' in csv_resp.headers["link"]
    # The exported CSV posts back as pure duplicates.
    back = client.post(URL, content=csv_resp.text, headers={**gw, "content-type": "text/csv"})
    assert back.json()["duplicates"] == 10
    naive = client.get(URL, headers=op, params={"from": "2024-01-01T00:00:00"})
    assert naive.status_code == 422
    assert naive.json()["errors"][0]["field"] == "from"
