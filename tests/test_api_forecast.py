"""POST/GET …/forecast (newest issue wins, persistence fallback) and the Open-Meteo client
against a response in its recorded format (tests/data; never the network)."""

from __future__ import annotations

import io
import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

import pytest
from starlette.testclient import TestClient

from controller.units import HOUR_S
from service.forecast.open_meteo import (
    OpenMeteoError,
    build_url,
    fetch_forecast,
    parse_response,
)
from tests.helpers.api import auth

NOW_H = int(time.time()) // HOUR_S * HOUR_S
URL = "/v1/buildings/house-1/forecast"
Z = "2024-01-01T00:00:00Z"
DATA = Path(__file__).parent / "data" / "open_meteo_forecast.json"


def iso(ts: int) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat()


@pytest.fixture
def gw(make_key: Any, building: dict[str, Any]) -> dict[str, str]:
    return auth(make_key("gateway", "house-1"))


def hours(start: int, n: int, t: float, q: float = 100.0) -> list[dict[str, Any]]:
    return [{"ts": iso(start + k * HOUR_S), "t_out_c": t, "q_sol_wm2": q} for k in range(n)]


def test_post_then_window_newest_issue_wins(client: TestClient, gw: dict[str, str]) -> None:
    newer = {"issued_at": iso(NOW_H - 60), "hours": hours(NOW_H, 6, 5.0)}
    older = {"issued_at": iso(NOW_H - 7200), "hours": hours(NOW_H, 12, -9.0)}
    first = client.post(URL, json=newer, headers=gw)
    assert first.status_code == 200, first.text
    assert first.json()["stored"] == 6
    client.post(URL, json=older, headers=gw)
    win = client.get(URL, headers=gw, params={"at": iso(NOW_H)}).json()
    assert len(win["hours"]) == 24
    assert [h["t_out_c"] for h in win["hours"][:6]] == [5.0] * 6  # the newer issue stayed
    assert [h["t_out_c"] for h in win["hours"][6:12]] == [-9.0] * 6
    assert {h["source"] for h in win["hours"][:12]} == {"forecast"}
    assert win["hours"][12]["source"] == "missing" and win["hours"][12]["t_out_c"] is None
    assert win["source"] == "mixed"


def test_window_falls_back_to_persistence(client: TestClient, gw: dict[str, str]) -> None:
    start = NOW_H - 24 * HOUR_S
    samples = [
        {"ts": iso(start + 300 * k), "t_in_c": 20.0, "t_out_c": float(k // 12), "q_sol_wm2": 0.0,
         "p_hp_kw": 1.0, "p_bh_kw": 0.0}
        for k in range(24 * 12)
    ]  # fmt: skip
    posted = client.post("/v1/buildings/house-1/telemetry", json={"samples": samples}, headers=gw)
    assert posted.json()["accepted"] == 24 * 12
    win = client.get(URL, headers=gw, params={"at": iso(NOW_H)}).json()
    assert win["source"] == "persistence"
    assert [h["t_out_c"] for h in win["hours"]] == [float(k) for k in range(24)]


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"hours": [{"ts": "2024-01-01T00:00:00", "t_out_c": 1, "q_sol_wm2": 0}]}, "hours[0].ts"),
        ({"hours": [{"ts": "2024-01-01T00:30:00Z", "t_out_c": 1, "q_sol_wm2": 0}]}, "hours[0].ts"),
        ({"hours": [{"ts": Z, "t_out_c": 99, "q_sol_wm2": 0}]}, "hours[0].t_out_c"),
        ({"hours": [{"ts": Z, "t_out_c": 1, "q_sol_wm2": -5}]}, "hours[0].q_sol_wm2"),
        ({"hours": []}, "hours"),
        ({"hours": [{"ts": "2024-01-01T00:00:00Z", "t_out_c": 1}]}, "hours[0].q_sol_wm2"),
    ],
)  # fmt: skip
def test_bad_forecast_is_422_and_nothing_stored(
    client: TestClient, gw: dict[str, str], body: dict[str, Any], field: str
) -> None:
    response = client.post(URL, json=body, headers=gw)
    assert response.status_code == 422
    assert field in {e["field"] for e in response.json()["errors"]}
    win = client.get(URL, headers=gw, params={"at": "2024-01-01T00:00:00Z"}).json()
    assert win["source"] == "missing"


def test_open_meteo_url() -> None:
    url = build_url(52.52, 13.42, forecast_days=3)
    parts = urlparse(url)
    assert parts.netloc == "api.open-meteo.com" and parts.path == "/v1/forecast"
    q = parse_qs(parts.query)
    assert q["hourly"] == ["temperature_2m,shortwave_radiation"]
    assert (q["latitude"], q["longitude"], q["forecast_days"]) == (["52.5200"], ["13.4200"], ["3"])
    assert q["timeformat"] == ["unixtime"] and q["timezone"] == ["GMT"]
    with pytest.raises(OpenMeteoError):
        build_url(95.0, 0.0)


def test_open_meteo_parse_recorded_response() -> None:
    doc = json.loads(DATA.read_text())
    parsed = parse_response(doc)
    t, temp, rad = (
        doc["hourly"]["time"],
        doc["hourly"]["temperature_2m"],
        doc["hourly"]["shortwave_radiation"],
    )
    # 47 hour intervals; the one whose radiation is the null at index 30 is left out.
    assert len(parsed) == 46
    by_hour = {h: (x, q) for h, x, q in parsed}
    assert t[29] not in by_hour
    for i in (0, 10, 40):
        assert by_hour[t[i]] == pytest.approx(((temp[i] + temp[i + 1]) / 2, rad[i + 1]))
    # ISO local times with an offset give the same hours.
    shifted = dict(doc, utc_offset_seconds=3600)
    shifted["hourly"] = dict(doc["hourly"])
    shifted["hourly"]["time"] = [
        datetime.fromtimestamp(x + 3600, UTC).strftime("%Y-%m-%dT%H:%M") for x in t
    ]
    assert parse_response(shifted) == parsed
    with pytest.raises(OpenMeteoError):
        parse_response({"hourly": {"time": [1]}})


def test_open_meteo_temperatures_must_be_celsius() -> None:
    doc = json.loads(DATA.read_text())
    fahrenheit = dict(doc, hourly_units={**doc["hourly_units"], "temperature_2m": "°F"})
    with pytest.raises(OpenMeteoError, match="looks like °F"):
        parse_response(fahrenheit)
    # An implausible outdoor value (here 77, °F-like) leaves out the hours it touches.
    hot = dict(doc, hourly=dict(doc["hourly"]))
    temps = list(doc["hourly"]["temperature_2m"])
    temps[5] = 77.0
    hot["hourly"]["temperature_2m"] = temps
    kept = {h for h, _, _ in parse_response(hot)}
    times = doc["hourly"]["time"]
    assert {h for h, _, _ in parse_response(doc)} - kept == {times[4], times[5]}


def test_open_meteo_fetch_uses_the_injected_opener() -> None:
    seen: list[str] = []

    def opener(url: str, timeout: float) -> io.BytesIO:
        seen.append(url)
        return io.BytesIO(DATA.read_bytes())

    assert len(fetch_forecast(52.52, 13.42, opener=opener)) == 46
    assert seen and seen[0].startswith("https://api.open-meteo.com/")

    def failing(url: str, timeout: float) -> io.BytesIO:
        raise OSError("no network")

    with pytest.raises(OpenMeteoError):
        fetch_forecast(52.52, 13.42, opener=failing)
