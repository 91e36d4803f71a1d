"""The dashboard's JSON (``/v1/dashboard``) and page, on a building seeded like the demo.

:func:`~tests.helpers.dashboard.seed_demo_like` fills a database through the repositories
the way the daemon would: a building, days of 5-minute telemetry of the simulated example
house under a PI thermostat (synthetic weather, timestamps ending now), parameter
versions with identifiability, MPC plans for the last hours and a span of fallback
plans. The browser test (``test_dashboard_browser.py``) uses it too. KPIs are checked
against a plain numpy evaluation of Eq. 7 on the stored hourly rows.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from fastapi import FastAPI
from numpy.testing import assert_allclose

from controller.model.params import ParamBounds
from controller.units import HOUR_S
from service.db.session import now_ts
from service.repo.buildings import create_building
from service.repo.telemetry import get_hourly
from tests.helpers.api import TestClient, auth
from tests.helpers.dashboard import (
    DAY_S,
    FALLBACK_REASON,
    ZONE,
    Seeded,
    seed_demo_like,
)


@pytest.fixture
def seeded(app: FastAPI) -> Seeded:
    with app.state.sessionmaker() as session:
        return seed_demo_like(session)


@pytest.fixture
def keys(app: FastAPI, seeded: Seeded, make_key: Callable[..., str]) -> dict[str, str]:
    with app.state.sessionmaker() as session:
        create_building(
            session,
            building_id="other",
            name="Other",
            timezone="UTC",
            p_hp_max_kw=2.0,
            p_bh_max_kw=0.0,
        )
        session.commit()
    return {
        "operator": make_key("operator"),
        "homeowner": make_key("homeowner", seeded.building_id),
        "other_homeowner": make_key("homeowner", "other"),
        "gateway": make_key("gateway", seeded.building_id),
    }


def _get(client: TestClient, path: str, key: str) -> Any:
    response = client.get(path, headers=auth(key))
    assert response.status_code == 200, response.text
    return response.json()


def test_page_and_static_files_need_no_key(client: TestClient) -> None:
    page = client.get("/dashboard")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    assert "script-src 'self'" in page.headers["content-security-policy"]
    assert 'src="dashboard/static/app.js"' in page.text
    for name, media in [
        ("app.js", "javascript"),
        ("vendor/uPlot.iife.min.js", "javascript"),
        ("style.css", "text/css"),
        ("vendor/uPlot.min.css", "text/css"),
    ]:
        response = client.get(f"/dashboard/static/{name}")
        assert response.status_code == 200, name
        assert media in response.headers["content-type"]
    redirect = client.get("/dashboard/", follow_redirects=False)
    assert redirect.status_code == 308
    assert client.get("/dashboard/static/../../settings.py").status_code == 404


def test_roles(client: TestClient, seeded: Seeded, keys: dict[str, str]) -> None:
    base = f"/v1/dashboard/buildings/{seeded.building_id}"
    operator_only = [
        f"{base}/telemetry",
        f"{base}/kpis",
        f"{base}/params",
        f"{base}/events",
        "/v1/dashboard/fleet",
    ]
    for path in operator_only:
        assert client.get(path, headers=auth(keys["homeowner"])).status_code == 403, path
        assert client.get(path, headers=auth(keys["gateway"])).status_code == 403, path
        assert client.get(path).status_code == 401, path
        _get(client, path, keys["operator"])
    assert _get(client, f"{base}/plan", keys["homeowner"])["building_id"] == seeded.building_id
    assert client.get(f"{base}/plan", headers=auth(keys["other_homeowner"])).status_code == 403
    assert client.get(f"{base}/plan", headers=auth(keys["gateway"])).status_code == 403
    me = _get(client, "/v1/dashboard/whoami", keys["homeowner"])
    assert me["role"] == "homeowner" and me["building_id"] == seeded.building_id
    assert _get(client, "/v1/dashboard/whoami", keys["operator"])["building_id"] is None
    assert (
        client.get("/v1/dashboard/buildings/nope/plan", headers=auth(keys["operator"])).status_code
        == 404
    )


def test_window_arguments_are_checked(
    client: TestClient, seeded: Seeded, keys: dict[str, str]
) -> None:
    base = f"/v1/dashboard/buildings/{seeded.building_id}"
    for query in ["days=0", "days=32", "to=9999-12-31T23:00:00Z", "to=2025-01-01T00:00:00"]:
        response = client.get(f"{base}/telemetry?{query}", headers=auth(keys["operator"]))
        assert response.status_code == 422, query
        assert response.headers["content-type"].startswith("application/problem+json")
    earlier = _get(client, f"{base}/telemetry?days=1&to=2020-06-01T12:30:00%2B02:00",
                   keys["operator"])  # fmt: skip
    assert earlier["to"] == "2020-06-01T11:00:00Z" and earlier["t_in_c"] == [None] * 24


def test_telemetry_window_is_the_stored_hours_with_local_targets(
    app: FastAPI, client: TestClient, seeded: Seeded, keys: dict[str, str]
) -> None:
    body = _get(
        client, f"/v1/dashboard/buildings/{seeded.building_id}/telemetry?days=7", keys["operator"]
    )
    ts = np.array(body["ts"])
    assert ts.size == 7 * 24 and np.all(np.diff(ts) == HOUR_S)
    assert ts[-1] == now_ts() // HOUR_S * HOUR_S  # the window ends with the current hour
    with app.state.sessionmaker() as session:
        hourly = get_hourly(
            session,
            building_id=seeded.building_id,
            start_ts=int(ts[0]),
            end_ts=int(ts[-1]) + HOUR_S,
        )
    t_in = np.array([np.nan if v is None else v for v in body["t_in_c"]])
    assert_allclose(t_in, hourly.values[:, 0], atol=1e-4, equal_nan=True)
    assert body["t_in_c"][list(ts).index(seeded.gap_hour_ts)] is None
    zone = ZoneInfo(ZONE)
    expected = [
        21.0 if 6 <= datetime.fromtimestamp(t, UTC).astimezone(zone).hour < 22 else 18.0
        for t in ts.tolist()
    ]
    assert body["target_c"] == expected
    assert body["timezone"] == ZONE


def _reference_kpis(hourly: Any, w_e: float, w_c: float, w_d: float) -> dict[str, float]:
    """Eq. 7 over the covered hours, written out directly: energy, |T - target|, daily peaks."""
    zone = ZoneInfo(ZONE)
    energy = discomfort = 0.0
    day_peak: dict[Any, float] = {}
    for i, h in enumerate(hourly.hour_ts.tolist()):
        if hourly.missing[i]:
            continue
        t_in, _, _, p_hp, p_bh = hourly.values[i]
        local = datetime.fromtimestamp(h, UTC).astimezone(zone)
        target = 21.0 if 6 <= local.hour < 22 else 18.0
        energy += p_hp + p_bh
        discomfort += abs(t_in - target)
        day_peak[local.date()] = max(day_peak.get(local.date(), 0.0), p_hp + p_bh)
    peaks = sum(day_peak.values())
    return {
        "energy_kwh": energy,
        "discomfort_degch": discomfort,
        "cost_usd": w_e * energy + w_c * discomfort + w_d * peaks,
    }


def test_kpis_match_eq7_on_the_stored_hours(
    app: FastAPI, client: TestClient, seeded: Seeded, keys: dict[str, str]
) -> None:
    body = _get(
        client, f"/v1/dashboard/buildings/{seeded.building_id}/kpis?days=2", keys["operator"]
    )
    # The window ends with the current hour but never past the newest sample (in the first
    # minutes of an hour that sample still lies in the previous one).
    end = now_ts() // HOUR_S * HOUR_S + HOUR_S
    start = max(end - 2 * DAY_S, seeded.first_ts)
    end = min(end, seeded.last_ts + 1)
    with app.state.sessionmaker() as session:
        window = get_hourly(session, building_id=seeded.building_id, start_ts=start, end_ts=end)
        everything = get_hourly(
            session,
            building_id=seeded.building_id,
            start_ts=seeded.first_ts,
            end_ts=seeded.last_ts + 1,
        )
    for got, hourly in [(body["window"], window), (body["all"], everything)]:
        ref = _reference_kpis(hourly, 0.15, 0.2, 0.8)
        for name, value in ref.items():
            assert_allclose(got[name], value, rtol=1e-5, err_msg=name)
        assert got["hours"] == int((~hourly.missing).sum())
        assert got["hours_missing"] == int(hourly.missing.sum())
    gap = list(everything.hour_ts).index(seeded.gap_hour_ts)
    assert everything.missing[gap]  # the gap is left out, never filled in
    assert body["all"]["energy_kwh"] > body["window"]["energy_kwh"] > 0


def test_params_history_in_columns(
    client: TestClient, seeded: Seeded, keys: dict[str, str]
) -> None:
    body = _get(client, f"/v1/dashboard/buildings/{seeded.building_id}/params", keys["operator"])
    assert [v["version"] for v in body["versions"]] == [1, 2, 3]
    c = body["theta_state"]["C"]
    assert c["bounds"] == list(ParamBounds().ranges["C"]) and c["unit"] == "kWh/°C"
    assert c["value"][0] > c["value"][1] > c["value"][2]
    assert body["theta_state"]["eta"]["identified"] == [False] * 3
    assert body["theta_state"]["eta"]["rel_se"] == [None] * 3
    assert body["theta_cost"]["O"]["value"] == [None, 2.0, 3.0]
    assert body["identifiability_summary"].startswith("All but eta")
    one = _get(
        client, f"/v1/dashboard/buildings/{seeded.building_id}/params?limit=1", keys["operator"]
    )
    assert [v["version"] for v in one["versions"]] == [3]


def test_events_merge_fallback_and_missing_plans(
    client: TestClient, seeded: Seeded, keys: dict[str, str]
) -> None:
    body = _get(
        client, f"/v1/dashboard/buildings/{seeded.building_id}/events?days=7", keys["operator"]
    )
    events = body["events"]
    kinds = [e["kind"] for e in events]
    assert kinds == ["fallback", "no-plan"]  # newest first
    fallback, no_plan = events
    assert fallback["from_ts"] == min(seeded.fallback_hours) and fallback["hours"] == 3
    assert fallback["reason"] == FALLBACK_REASON
    assert no_plan["to"] == datetime.fromtimestamp(min(seeded.mpc_hours), UTC).strftime(
        "%Y-%m-%dT%H:%M:%SZ"
    )
    assert body["mpc_hours"] == len(seeded.mpc_hours)
    assert body["fallback_hours"] == body["hours"] - len(seeded.mpc_hours)


def test_fleet_state(client: TestClient, seeded: Seeded, keys: dict[str, str]) -> None:
    body = _get(client, "/v1/dashboard/fleet", keys["operator"])
    rows = {r["id"]: r for r in body["buildings"]}
    demo, other = rows["demo"], rows["other"]
    assert demo["fresh"] is True and demo["data_age_s"] <= body["fresh_after_s"]
    assert demo["source_now"] == "mpc"
    assert demo["last_cycle"]["source"] == "mpc"
    assert demo["plausible"] is True and demo["param_version"] == 3
    assert demo["not_identified"] == ["eta"]
    assert other["fresh"] is False and other["last_sample_at"] is None
    assert other["source_now"] == "fallback" and other["plausible"] is None
    scoped = _get(client, "/v1/dashboard/fleet", _scoped_operator(client, keys))
    assert [r["id"] for r in scoped["buildings"]] == ["demo"]


def test_fleet_is_paged(client: TestClient, seeded: Seeded, keys: dict[str, str]) -> None:
    first = client.get("/v1/dashboard/fleet?limit=1", headers=auth(keys["operator"]))
    assert first.status_code == 200, first.text
    body = first.json()
    assert [r["id"] for r in body["buildings"]] == ["demo"]
    assert body["next"] == "/v1/dashboard/fleet?limit=1&after=demo"
    assert first.headers["link"] == f'<{body["next"]}>; rel="next"'
    last = _get(client, body["next"], keys["operator"])
    assert [r["id"] for r in last["buildings"]] == ["other"] and last["next"] is None
    too_many = client.get("/v1/dashboard/fleet?limit=1001", headers=auth(keys["operator"]))
    assert too_many.status_code == 422 and "limit" in too_many.text


def _scoped_operator(client: TestClient, keys: dict[str, str]) -> str:
    from service.repo.keys import create_key

    app = client.app
    assert isinstance(app, FastAPI)
    with app.state.sessionmaker() as s:
        _, token = create_key(s, role="operator", building_id="demo")
        s.commit()
    return token


def test_plan_view_follows_the_stored_plan(
    client: TestClient, seeded: Seeded, keys: dict[str, str]
) -> None:
    plan = _get(client, f"/v1/dashboard/buildings/{seeded.building_id}/plan", keys["homeowner"])
    assert plan["source"] == "mpc" and len(plan["ts"]) == 24
    assert_allclose(np.array(plan["t_in_c"]) - np.array(plan["target_c"]), 0.2, atol=1e-9)
    assert plan["w_c_usd_per_degc_h"] == 0.2 and plan["timezone"] == ZONE
