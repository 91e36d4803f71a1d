"""Bounded work per request, and links that do not come from the Host header (issue #18,
items 5 and 6).

``POST /prices`` answers what it stored, not the span between the hours posted; the
lists (buildings, away periods, parameter history, telemetry) are paged with relative
``next``/``Link`` URLs; a telemetry answer lists at most 1000 rejections (``rejected``
counts them all).
"""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any

from starlette.testclient import TestClient

from controller.units import HOUR_S as H
from service.ingest import MAX_LISTED_REJECTIONS
from tests.helpers.api import BUILDING, auth

B = "/v1/buildings/house-1"


def _iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat()


def _next(response: Any) -> str | None:
    link = response.headers.get("link")
    if link is None:
        return None
    url, rel = link.split(";")
    assert rel.strip() == 'rel="next"'
    target = url.strip().strip("<>")
    assert target.startswith("/") and "//" not in target, target  # relative, no host
    return target


def test_post_prices_answers_what_it_stored(
    client: TestClient, building: dict[str, Any], operator_key: str
) -> None:
    hour = int(time.time()) // H * H
    far = hour + 365 * 24 * H  # a year apart: the span would be 8761 hours
    body = {
        "hours": [{"ts": _iso(far), "usd_per_kwh": 0.3}, {"ts": _iso(hour), "usd_per_kwh": 0.1}]
    }
    r = client.post(f"{B}/prices", json=body, headers=auth(operator_key))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["stored"] == 2
    assert out["hours"] == [
        {"ts": _iso(hour).replace("+00:00", "Z"), "usd_per_kwh": 0.1, "posted": True},
        {"ts": _iso(far).replace("+00:00", "Z"), "usd_per_kwh": 0.3, "posted": True},
    ]


def test_buildings_are_paged_with_relative_links(client: TestClient, operator_key: str) -> None:
    headers = {**auth(operator_key), "host": "evil.example"}
    ids = [f"house-{k:02d}" for k in range(7)]
    for bid in ids:
        body = {**BUILDING, "id": bid}
        assert client.post("/v1/buildings", json=body, headers=headers).status_code == 201
    seen: list[str] = []
    url: str | None = "/v1/buildings?limit=3"
    pages = 0
    while url is not None:
        r = client.get(url, headers=headers)
        assert r.status_code == 200 and len(r.json()) <= 3
        seen += [b["id"] for b in r.json()]
        url = _next(r)
        pages += 1
    assert seen == ids and pages == 3
    assert "evil" not in str(client.get("/v1/buildings?limit=1", headers=headers).headers)


def test_away_periods_are_paged(
    client: TestClient, building: dict[str, Any], operator_key: str
) -> None:
    headers = auth(operator_key)
    day = 24 * H
    start = (int(time.time()) // day + 2) * day
    for k in range(5):
        body = {"start": _iso(start + 2 * k * day), "end": _iso(start + (2 * k + 1) * day),
                "setpoint_c": 16.0}  # fmt: skip
        assert client.post(f"{B}/away", json=body, headers=headers).status_code == 201
    got: list[int] = []
    url: str | None = f"{B}/away?limit=2"
    while url is not None:
        r = client.get(url, headers=headers)
        assert r.status_code == 200 and len(r.json()) <= 2
        got += [a["id"] for a in r.json()]
        url = _next(r)
    assert len(got) == 5 and len(set(got)) == 5
    assert client.get(f"{B}/away", headers=headers).headers.get("link") is None
    # A cursor whose id no INTEGER column holds (found by a random Schemathesis run).
    r = client.get(f"{B}/away", params={"after": "40-9793413800"}, headers=headers)
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "after"


def test_next_urls_ignore_the_host_header(
    client: TestClient, building: dict[str, Any], operator_key: str, make_key: Any
) -> None:
    headers = {**auth(operator_key), "host": "evil.example"}
    gateway = auth(make_key("gateway", "house-1"))
    t0 = (int(time.time()) // H - 3) * H
    samples = [
        {"ts": _iso(t0 + 300 * k), "t_in_c": 20.0, "t_out_c": 3.0, "q_sol_wm2": 0.0,
         "p_hp_kw": 1.0, "p_bh_kw": 0.0}
        for k in range(6)
    ]  # fmt: skip
    assert client.post(f"{B}/telemetry", json={"samples": samples}, headers=gateway).is_success
    r = client.get(f"{B}/telemetry?limit=2", headers=headers)
    assert r.json()["next"] == _next(r)
    assert "evil" not in r.json()["next"] and r.json()["next"].startswith(f"{B}/telemetry?")
    theta = {"C": 5.0, "R_m": 1.0, "R_out": 8.0, "T_m": 20.0, "eta": 0.95, "alpha": 3.0}
    body = {**BUILDING, "id": "house-2", "theta_state": theta}
    assert client.post("/v1/buildings", json=body, headers=headers).status_code == 201
    from service.repo.params import add_param_version

    with client.app.state.sessionmaker() as s:  # type: ignore[attr-defined]
        add_param_version(s, building_id="house-2", theta_state=theta, reason="test")
        s.commit()
    r = client.get("/v1/buildings/house-2/params/history?limit=1", headers=headers)
    assert r.json()["next"].startswith("/v1/buildings/house-2/params/history?")


def test_rejections_listed_are_bounded(
    client: TestClient, building: dict[str, Any], make_key: Any
) -> None:
    gateway = auth(make_key("gateway", "house-1"))
    t0 = (int(time.time()) // H - 200) * H
    n = MAX_LISTED_REJECTIONS + 50
    bad = [
        {"ts": _iso(t0 + 300 * k), "t_in_c": 99.0, "t_out_c": 3.0, "q_sol_wm2": 0.0,
         "p_hp_kw": 1.0, "p_bh_kw": 0.0}
        for k in range(n)
    ]  # fmt: skip
    out = client.post(f"{B}/telemetry", json={"samples": bad}, headers=gateway).json()
    assert out["rejected"] == n and len(out["rejections"]) == MAX_LISTED_REJECTIONS
